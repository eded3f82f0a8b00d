"""The contract every guide meets: one ``posterior`` signature for every family, used by
training, prediction and every read-out, and the model's ``forward`` signature."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import pyro.distributions as dist
from torch import Tensor

__all__ = ["Guide"]


@runtime_checkable
class Guide(Protocol):
    """q(mu | F, state) per row. ``posterior`` returns the distribution itself (batch shape
    (N,)), so read-outs use its ``cdf``/``icdf``/``log_prob`` whatever the family."""

    def posterior(self, inputs: Tensor, obs: Tensor | None, *, index: Tensor | None = None,
                  mu_label: Tensor | None = None) -> dist.Distribution: ...

    def forward(self, inputs: Tensor, obs: Tensor | None = None, *,
                mu_label: Tensor | None = None, index: Tensor | None = None,
                num_data: int | None = None) -> Tensor: ...
