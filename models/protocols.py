"""The contracts every model part meets: a user's part is checked against them when a
model is built, and an error names the missing method."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import pyro.distributions as dist
from torch import Tensor

__all__ = ["Prior", "Likelihood", "Decoder", "check_part"]


@runtime_checkable
class Prior(Protocol):
    """p(mu) per row, with the informative prior N(mu_GT, sigma(state)^2) on labelled rows.

    ``gaussian_params``: (loc, scale) of a Gaussian kernel for the guide's closed-form label
    update, or None when there is none. A prior fitted to held-out runs after the tire model
    has ``calibrates`` True and ``calibrate(inputs, mu, kernel=None) -> dict`` (labels NaN
    where unlabelled), which training calls before refitting the guide; one whose
    ``cross_fits`` is True gets every training run's rows with their out-of-fold kernels,
    fitted from ``restarted(seed)`` copies (:mod:`rfe_pyro.inference.prior_fit`)."""

    @property
    def support(self) -> tuple[float, float]: ...

    def distribution(self, inputs: Tensor, mu_label: Tensor | None = None,
                     sigma=None) -> dist.Distribution: ...


@runtime_checkable
class Likelihood(Protocol):
    """p(F | loc, scale): a distribution with event dim 1 over the observed forces."""

    def __call__(self, loc: Tensor, scale: Tensor) -> dist.Distribution: ...


@runtime_checkable
class Decoder(Protocol):
    """An ``nn.Module`` whose ``forward(mu, inputs)`` gives the likelihood's (loc, scale)."""

    def forward(self, mu: Tensor, inputs: Tensor) -> tuple[Tensor, Tensor]: ...

    def parameters(self, recurse: bool = True): ...


def check_part(obj: object, protocol: type, kind: str, name: str) -> None:
    """Raise TypeError naming the methods ``obj`` lacks to be a ``protocol``."""
    if isinstance(obj, protocol):
        return
    import typing

    attrs = getattr(protocol, "__protocol_attrs__", None) or typing._get_protocol_attrs(protocol)
    want = [m for m in attrs if not m.startswith("_") or m == "__call__"]
    missing = [m for m in sorted(want) if not hasattr(obj, m)]
    raise TypeError(f"{kind} {name!r} ({type(obj).__name__}) is not a {protocol.__name__}: "
                    f"it lacks {', '.join(missing) or 'the protocol methods'}")
