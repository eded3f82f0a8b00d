"""Priors on the road friction mu, each with its semi-supervised informative twin.

Every prior builds, in one place (:meth:`distribution`), the prior of a batch of rows: the
population prior for unlabelled rows and N(mu_GT, sigma(state)^2) (restricted to the
prior's support) for labelled rows, so that the latent means friction (paper Sec. III).
"""

from __future__ import annotations

from dataclasses import dataclass

import pyro.distributions as dist
import torch
from torch import Tensor

from rfe_pyro.data.schema import MU_LOC, MU_SCALE, SLIP_REF
from rfe_pyro.distributions import TruncatedNormal, scaled_beta

__all__ = ["LabelSigma", "NormalPrior", "TruncatedNormalPrior", "BetaPrior"]


@dataclass(frozen=True)
class LabelSigma:
    """sigma(state) of the informative prior: wide at low slip, where the data say little.

    ``sigma = high + (low - high) * exp(-e^2)``, with excitation
    ``e = |(kappa / kappa_ref, alpha / alpha_ref)|``; the references are the paper's
    low-excitation limits. At zero slip sigma = ``low`` (about the population prior's spread,
    so labelled and unlabelled rows ask the same of the amortized guide there).
    """

    high_excitation: float = 0.03
    low_excitation: float = 0.3
    kappa_ref: float = SLIP_REF["kappa"]
    alpha_ref: float = SLIP_REF["alpha"]

    def __post_init__(self) -> None:
        if not 0 < self.high_excitation <= self.low_excitation:
            raise ValueError("LabelSigma needs 0 < high_excitation <= low_excitation")
        if self.kappa_ref <= 0 or self.alpha_ref <= 0:
            raise ValueError("LabelSigma references must be > 0")

    def __call__(self, inputs: Tensor) -> Tensor:
        e2 = (inputs[..., 0] / self.kappa_ref) ** 2 + (inputs[..., 1] / self.alpha_ref) ** 2
        return self.high_excitation + (self.low_excitation - self.high_excitation) * torch.exp(-e2)


def _labels(mu_label: Tensor | None, n: int, like: Tensor) -> tuple[Tensor, Tensor]:
    if mu_label is None:
        return torch.zeros(n, dtype=torch.bool), torch.zeros(n, dtype=like.dtype)
    labelled = torch.isfinite(mu_label)
    return labelled, torch.nan_to_num(mu_label, nan=0.5).to(like.dtype)


def _mixed_params(inputs: Tensor, mu_label: Tensor | None, sigma: LabelSigma, loc: float,
                  scale: float) -> tuple[Tensor, Tensor]:
    """Per-row (loc, scale): the population prior's, or (mu_GT, sigma(state)) if labelled."""
    labelled, mu_gt = _labels(mu_label, inputs.shape[0], inputs)
    return (torch.where(labelled, mu_gt, torch.full_like(mu_gt, loc)),
            torch.where(labelled, sigma(inputs), torch.full_like(mu_gt, scale)))


@dataclass(frozen=True)
class NormalPrior:
    """mu ~ Normal(loc, scale) (the paper's choice); default matches friction 0.1..1.0."""

    loc: float = MU_LOC
    scale: float = MU_SCALE
    name = "normal"

    def __post_init__(self) -> None:
        if self.scale <= 0:
            raise ValueError("NormalPrior.scale must be > 0")

    @property
    def support(self) -> tuple[float, float]:
        return (-float("inf"), float("inf"))

    @property
    def gaussian_params(self) -> tuple[float, float]:
        """(loc, scale) of the Gaussian kernel: what a label update divides out."""
        return (self.loc, self.scale)

    def distribution(self, inputs: Tensor, mu_label: Tensor | None = None,
                     sigma: LabelSigma = LabelSigma()) -> dist.Distribution:
        loc, scale = _mixed_params(inputs, mu_label, sigma, self.loc, self.scale)
        return dist.Normal(loc, scale)  # one family: TraceMeanField_ELBO's KL stays analytic


@dataclass(frozen=True)
class TruncatedNormalPrior:
    """mu ~ TruncatedNormal(loc, scale; low, high), by default on (0, 1.5)."""

    loc: float = MU_LOC
    scale: float = 0.35
    low: float = 0.0
    high: float = 1.5
    name = "truncnormal"

    @property
    def gaussian_params(self) -> tuple[float, float]:
        """(loc, scale) of the Gaussian kernel: what a label update divides out."""
        return (self.loc, self.scale)

    def __post_init__(self) -> None:
        if self.scale <= 0 or not self.low < self.high:
            raise ValueError("TruncatedNormalPrior needs scale > 0 and low < high")

    @property
    def support(self) -> tuple[float, float]:
        return (self.low, self.high)

    def distribution(self, inputs: Tensor, mu_label: Tensor | None = None,
                     sigma: LabelSigma = LabelSigma()) -> dist.Distribution:
        loc, scale = _mixed_params(inputs, mu_label, sigma, self.loc, self.scale)
        return TruncatedNormal(loc, scale, self.low, self.high)


@dataclass(frozen=True)
class BetaPrior:
    """mu = low + (high - low) * Beta(a, b); labelled rows: TruncatedNormal on the interval."""

    a: float = 1.5
    b: float = 1.5
    low: float = 0.0
    high: float = 1.2
    name = "beta"
    #: no Gaussian kernel: a labelled row cannot be updated in closed form
    gaussian_params = None

    def __post_init__(self) -> None:
        if self.a <= 0 or self.b <= 0 or not self.low < self.high:
            raise ValueError("BetaPrior needs a, b > 0 and low < high")

    @property
    def support(self) -> tuple[float, float]:
        return (self.low, self.high)

    def distribution(self, inputs: Tensor, mu_label: Tensor | None = None,
                     sigma: LabelSigma = LabelSigma()) -> dist.Distribution:
        n = inputs.shape[0]
        labelled, mu_gt = _labels(mu_label, n, inputs)
        base = scaled_beta(torch.full((n,), self.a, dtype=inputs.dtype),
                           torch.full((n,), self.b, dtype=inputs.dtype), self.low, self.high)
        if not bool(labelled.any()):
            return base
        informative = TruncatedNormal(mu_gt.clamp(self.low, self.high), sigma(inputs),
                                      self.low, self.high)
        return dist.MaskedMixture(labelled, base, informative)



