"""Likelihood families p(F | loc, scale): each builds the observation distribution in one
place, used by the model, by Predictive and by every read-out of the tire model.

A family is any callable ``(loc, scale) -> Distribution`` with event shape (n_forces,); the
diagonal covariance of the paper is the ``to_event(1)`` of independent components.
"""

from __future__ import annotations

from dataclasses import dataclass

import pyro.distributions as dist
from torch import Tensor

from rfe_pyro.fields import check_kinds

__all__ = ["GaussianLikelihood", "StudentTLikelihood"]


@dataclass(frozen=True)
class GaussianLikelihood:
    """F ~ Normal(loc, diag(scale^2)) (paper eq. 5)."""

    name = "gaussian"

    def __call__(self, loc: Tensor, scale: Tensor) -> dist.Distribution:
        return dist.Normal(loc, scale).to_event(1)


@dataclass(frozen=True)
class StudentTLikelihood:
    """F ~ StudentT(df, loc, scale) per component: robust to outlying force measurements."""

    df: float = 4.0
    name = "studentt"

    def __post_init__(self) -> None:
        check_kinds(self)  # a value of another kind, NaN or infinity, named first
        if self.df <= 2:
            raise ValueError("StudentTLikelihood.df must be > 2 (finite variance)")

    def __call__(self, loc: Tensor, scale: Tensor) -> dist.Distribution:
        return dist.StudentT(self.df, loc, scale).to_event(1)



