"""Distributions that Pyro lacks: a reparameterized truncated Normal, a Beta on an interval."""

from __future__ import annotations

import math

import pyro.distributions as dist
import torch
from pyro.distributions import constraints
from torch import Tensor
from torch.distributions.utils import broadcast_all

__all__ = ["TruncatedNormal", "scaled_beta"]

_LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)


def _ndtr(x: Tensor) -> Tensor:
    return torch.special.ndtr(x)


class TruncatedNormal(dist.TorchDistribution):
    """Normal(loc, scale) restricted to (low, high), reparameterized through its inverse CDF.

    Meant for locations inside or near the interval (priors on friction, bounded guides);
    far-tail truncations lose precision.
    """

    arg_constraints = {"loc": constraints.real, "scale": constraints.positive,
                       "low": constraints.real, "high": constraints.real}
    has_rsample = True

    def __init__(self, loc: Tensor | float, scale: Tensor | float, low: Tensor | float,
                 high: Tensor | float, validate_args: bool | None = None) -> None:
        self.loc, self.scale, self.low, self.high = broadcast_all(loc, scale, low, high)
        self._a = (self.low - self.loc) / self.scale
        self._b = (self.high - self.loc) / self.scale
        self._cdf_a = _ndtr(self._a)
        self._Z = (_ndtr(self._b) - self._cdf_a).clamp(min=1e-30)
        super().__init__(self.loc.shape, validate_args=validate_args)
        if self._validate_args and not torch.all(self.low < self.high):
            raise ValueError("TruncatedNormal needs low < high")

    @constraints.dependent_property(is_discrete=False, event_dim=0)
    def support(self) -> constraints.Constraint:
        return constraints.interval(self.low, self.high)

    def expand(self, batch_shape: torch.Size, _instance: object = None) -> TruncatedNormal:
        shape = torch.Size(batch_shape)
        return TruncatedNormal(self.loc.expand(shape), self.scale.expand(shape),
                               self.low.expand(shape), self.high.expand(shape),
                               validate_args=False)

    def _phi(self, z: Tensor) -> Tensor:
        return torch.exp(-0.5 * z * z - _LOG_SQRT_2PI)

    @property
    def mean(self) -> Tensor:
        return self.loc + self.scale * (self._phi(self._a) - self._phi(self._b)) / self._Z

    @property
    def variance(self) -> Tensor:
        a, b, Z = self._a, self._b, self._Z
        pa, pb = self._phi(a), self._phi(b)
        # a*phi(a) -> 0 as a -> -inf; nan_to_num guards the infinite-bound case
        ta = torch.nan_to_num(a * pa, nan=0.0, posinf=0.0, neginf=0.0)
        tb = torch.nan_to_num(b * pb, nan=0.0, posinf=0.0, neginf=0.0)
        return self.scale**2 * (1 + (ta - tb) / Z - ((pa - pb) / Z) ** 2)

    def cdf(self, value: Tensor) -> Tensor:
        z = (value - self.loc) / self.scale
        return ((_ndtr(z) - self._cdf_a) / self._Z).clamp(0.0, 1.0)

    def icdf(self, p: Tensor) -> Tensor:
        q = self._cdf_a + p * self._Z
        q = q.clamp(torch.finfo(q.dtype).tiny, 1 - torch.finfo(q.dtype).eps)
        x = self.loc + self.scale * torch.special.ndtri(q)
        return torch.minimum(torch.maximum(x, self.low), self.high)

    def rsample(self, sample_shape: torch.Size = torch.Size()) -> Tensor:
        shape = self._extended_shape(sample_shape)
        u = torch.rand(shape, dtype=self.loc.dtype, device=self.loc.device)
        return self.icdf(u)

    def log_prob(self, value: Tensor) -> Tensor:
        if self._validate_args:
            self._validate_sample(value)
        z = (value - self.loc) / self.scale
        lp = -0.5 * z * z - _LOG_SQRT_2PI - torch.log(self.scale) - torch.log(self._Z)
        inside = (value >= self.low) & (value <= self.high)
        return torch.where(inside, lp, -torch.inf)

    def entropy(self) -> Tensor:
        a, b, Z = self._a, self._b, self._Z
        ta = torch.nan_to_num(a * self._phi(a), nan=0.0, posinf=0.0, neginf=0.0)
        tb = torch.nan_to_num(b * self._phi(b), nan=0.0, posinf=0.0, neginf=0.0)
        return (0.5 + _LOG_SQRT_2PI + torch.log(self.scale) + torch.log(Z)
                + 0.5 * (ta - tb) / Z)


def scaled_beta(a: Tensor | float, b: Tensor | float, low: float, high: float,
                ) -> dist.TransformedDistribution:
    """Beta(a, b) mapped affinely onto (low, high)."""
    a_t, b_t = broadcast_all(a, b)
    return dist.TransformedDistribution(
        dist.Beta(a_t, b_t), [dist.transforms.AffineTransform(low, high - low)])
