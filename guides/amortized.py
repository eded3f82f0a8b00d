"""Amortized friction estimators q_phi(mu | F, kappa, alpha, Fz) as Pyro guides."""

from __future__ import annotations

from collections.abc import Sequence

import pyro
import pyro.distributions as dist
import torch
import torch.nn.functional as F
from pyro.nn import PyroModule
from torch import Tensor

from rfe_pyro.distributions import TruncatedNormal
from rfe_pyro.nets import MLP, Normalizer

__all__ = ["AmortizedNormalGuide", "AmortizedBoundedGuide"]

_MU_LOC, _MU_SCALE = 0.55, 0.3


class _Encoder(PyroModule):
    """Shared machinery: features of (state, forces) -> MLP -> two raw outputs per row."""

    def __init__(self, normalizer: Normalizer, hidden: Sequence[int] = (20, 100),
                 activation: str = "tanh") -> None:
        super().__init__()
        self.normalizer = normalizer
        self.net = MLP(3 + normalizer.n_forces, hidden, 2, activation)

    def raw(self, inputs: Tensor, obs: Tensor) -> tuple[Tensor, Tensor]:
        out = self.net(self.normalizer.encoder_features(inputs, obs))
        return out[..., 0], out[..., 1]

    def posterior(self, inputs: Tensor, obs: Tensor,
                  index: Tensor | None = None) -> dist.Distribution:
        """q(mu | F, state) of each row; ``index`` is unused (amortized)."""
        raise NotImplementedError

    def forward(self, inputs: Tensor, obs: Tensor | None = None, *,
                mu_label: Tensor | None = None, index: Tensor | None = None,
                num_data: int | None = None) -> Tensor:
        if obs is None:
            raise ValueError("an amortized guide needs the observed forces obs")
        n = inputs.shape[0]
        if index is None:
            index = torch.arange(n)
        with pyro.settings.context(module_local_params=True), pyro.plate(
                "data", num_data or n, subsample=index):
            return pyro.sample("mu", self.posterior(inputs, obs))


class AmortizedNormalGuide(_Encoder):
    """q(mu | F, state) = Normal(loc, scale) from an MLP (paper: hidden 20, 100; eq. 5).

    ``forward(inputs, obs, *, mu_label=None, index=None, num_data=None)`` as the model's;
    ``posterior(inputs, obs)`` builds q, the one place it is built.
    """

    def posterior(self, inputs: Tensor, obs: Tensor,
                  index: Tensor | None = None) -> dist.Distribution:
        a, b = self.raw(inputs, obs)
        return dist.Normal(_MU_LOC + _MU_SCALE * a, _MU_SCALE * F.softplus(b) + 1e-4)


class AmortizedBoundedGuide(_Encoder):
    """q(mu | F, state) = TruncatedNormal on the prior's support (low, high)."""

    def __init__(self, normalizer: Normalizer, low: float = 0.0, high: float = 1.5,
                 hidden: Sequence[int] = (20, 100), activation: str = "tanh") -> None:
        if not low < high:
            raise ValueError("AmortizedBoundedGuide needs low < high")
        super().__init__(normalizer, hidden, activation)
        self.low, self.high = float(low), float(high)

    def posterior(self, inputs: Tensor, obs: Tensor,
                  index: Tensor | None = None) -> dist.Distribution:
        a, b = self.raw(inputs, obs)
        width = self.high - self.low
        # location kept inside the support, so the truncation never sits in a far tail
        loc = self.low + width * torch.sigmoid(a + torch.logit(torch.tensor(
            (_MU_LOC - self.low) / width).clamp(0.01, 0.99)))
        return TruncatedNormal(loc, _MU_SCALE * F.softplus(b) + 1e-4, self.low, self.high)
