"""Distributions that Pyro lacks: a reparameterized truncated Normal, a Beta on an interval."""

from __future__ import annotations

import math
from collections.abc import Sequence
from statistics import NormalDist

import pyro.distributions as dist
import torch
from pyro.distributions import constraints
from torch import Tensor
from torch.distributions.utils import broadcast_all

__all__ = ["TruncatedNormal", "scaled_beta", "NormalMixture1D", "SplineNormal", "Where1D",
           "implicit_rsample"]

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


# ---------------------------------------------------------------------------------------
# Families for amortized guides beyond the Gaussian. Every read-out (mean, sd, cdf, icdf,
# log_prob) is the distribution's own, so they are scored like any other guide.

#: Gauss-Hermite nodes for a mixture's entropy (its log density is smooth in each component)
_GH_NODES = 64


def _gauss_hermite(dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    import numpy as np

    x, w = np.polynomial.hermite_e.hermegauss(_GH_NODES)
    return (torch.as_tensor(x, dtype=dtype), torch.as_tensor(w / w.sum(), dtype=dtype))


def implicit_rsample(x: Tensor, cdf: Tensor, log_density: Tensor) -> Tensor:
    """Implicit reparameterization (Figurnov et al. 2018) of a draw ``x`` made without
    gradient: the value is ``x``; the gradient with respect to the parameters is
    ``-dF(x)/dtheta / f(x)``, from the family's own differentiable ``cdf`` at ``x``."""
    return x - (cdf - cdf.detach()) / log_density.detach().exp().clamp(min=1e-30)


class NormalMixture1D(dist.TorchDistribution):
    """A mixture of K Normals per row: ``logits``, ``loc``, ``scale`` of shape batch + (K,).

    Exact cdf, log_prob and moments; icdf by bisection inside the bracket of the components'
    quantiles (the mixture's p-quantile lies between their smallest and largest), at most
    60 steps, fewer where the bracket stops moving (``quantiles``: 32 steps at constant
    levels, for read-outs and exports); rsample by
    implicit reparameterization, so the mixture weights get pathwise gradients too.
    """

    arg_constraints = {"logits": constraints.real_vector, "loc": constraints.real_vector,
                       "scale": constraints.independent(constraints.positive, 1)}
    support = constraints.real
    has_rsample = True
    _BISECTIONS = 60
    #: :meth:`quantiles`' steps: within 2**-33 of the bracket of icdf's fixed point
    _QUANTILE_STEPS = 32

    def __init__(self, logits: Tensor, loc: Tensor, scale: Tensor,
                 validate_args: bool | None = None) -> None:
        self.logits, self.loc, self.scale = torch.broadcast_tensors(logits, loc, scale)
        self.log_weights = self.logits - self.logits.logsumexp(-1, keepdim=True)
        super().__init__(self.loc.shape[:-1], validate_args=validate_args)

    def expand(self, batch_shape: torch.Size, _instance: object = None) -> NormalMixture1D:
        shape = torch.Size(batch_shape) + self.loc.shape[-1:]
        return NormalMixture1D(self.logits.expand(shape), self.loc.expand(shape),
                               self.scale.expand(shape), validate_args=False)

    @property
    def mean(self) -> Tensor:
        return (self.log_weights.exp() * self.loc).sum(-1)

    @property
    def variance(self) -> Tensor:
        w = self.log_weights.exp()
        second = (w * (self.scale**2 + self.loc**2)).sum(-1)
        return (second - self.mean**2).clamp(min=0)

    def log_prob(self, value: Tensor) -> Tensor:
        z = (value[..., None] - self.loc) / self.scale
        lp = -0.5 * z * z - _LOG_SQRT_2PI - torch.log(self.scale)
        return (self.log_weights + lp).logsumexp(-1)

    def cdf(self, value: Tensor) -> Tensor:
        return self._cdf(value, self.log_weights.exp())

    def _cdf(self, value: Tensor, weights: Tensor) -> Tensor:
        z = (value[..., None] - self.loc) / self.scale
        return (weights * _ndtr(z)).sum(-1).clamp(0.0, 1.0)

    def icdf(self, p: Tensor) -> Tensor:
        comp = self.loc + self.scale * torch.special.ndtri(p[..., None].clamp(1e-12, 1 - 1e-12))
        return self._bisect(p, comp)

    def quantiles(self, levels: Sequence[float]) -> Tensor:
        """(len(levels),) + batch: the quantiles at constant levels for every row, in a fixed
        number of ops, so that a traced graph (an export) runs them on any row: icdf's
        bisection from the same bracket (each level's standard Normal quantile a number, not
        an op: ONNX has no ndtri), :attr:`_QUANTILE_STEPS` steps and no early stop. Both
        make the same choices step by step, so icdf's end lies in this bracket: the two
        differ by at most half its width, ``(hi - lo) / 2**33`` of the first bracket (1e-9
        for a bracket of 8, a hundredth of float32's spacing at 1), and the rounding of the
        midpoints (an ulp), on every row. All levels in one bisection (elementwise, so each
        level's bits are its own)."""
        if not levels or not all(0.0 < t < 1.0 for t in levels):
            raise ValueError(f"levels must be one or more numbers in (0, 1), got {levels}")
        shape = (len(levels),) + (1,) * self.loc.dim()
        z = torch.tensor([NormalDist().inv_cdf(t) for t in levels], dtype=torch.float64)
        p = torch.tensor(levels, dtype=self.loc.dtype).reshape(shape[:-1])
        return self._bisect(p.expand((len(levels),) + self.batch_shape),
                            self.loc + self.scale * z.to(self.loc.dtype).reshape(shape),
                            steps=self._QUANTILE_STEPS)

    def _bisect(self, p: Tensor, comp: Tensor, steps: int | None = None) -> Tensor:
        """Bisection for cdf(x) = p between the smallest and largest of the components'
        p-quantiles ``comp`` (batch + (K,)): ``steps`` steps, or (None) until the bracket
        stops moving, at most :attr:`_BISECTIONS`."""
        lo, hi = comp.min(-1).values, comp.max(-1).values
        with torch.no_grad():
            weights = self.log_weights.exp()  # once, not per step: the same bits
            for _ in range(self._BISECTIONS if steps is None else steps):
                mid = 0.5 * (lo + hi)
                below = self._cdf(mid, weights) < p
                new_lo, new_hi = torch.where(below, mid, lo), torch.where(below, hi, mid)
                # a step that moves no end is a fixed point: every later step would repeat
                # it, so stopping gives the same bits (float32 gets there in ~40 steps)
                if steps is None and torch.equal(new_lo, lo) and torch.equal(new_hi, hi):
                    break
                lo, hi = new_lo, new_hi
        return 0.5 * (lo + hi)

    def rsample(self, sample_shape: torch.Size = torch.Size()) -> Tensor:
        shape = self._extended_shape(sample_shape)
        with torch.no_grad():
            k = torch.distributions.Categorical(logits=self.logits).sample(sample_shape)
            loc = self.loc.expand(shape + self.loc.shape[-1:]).gather(-1, k[..., None])
            scale = self.scale.expand(shape + self.loc.shape[-1:]).gather(-1, k[..., None])
            x = (loc + scale * torch.randn_like(loc)).squeeze(-1)
        return implicit_rsample(x, self.cdf(x), self.log_prob(x))

    def entropy(self) -> Tensor:
        x, w = _gauss_hermite(self.loc.dtype)  # by quadrature over the mixture's draws
        z = self.loc[None] + self.scale[None] * x.reshape((-1,) + (1,) * self.loc.dim())
        lp = self.log_prob(z.movedim(-1, 0))  # (K, G, batch)
        return -(self.log_weights.exp().movedim(-1, 0)
                 * (w.reshape((1, -1) + (1,) * len(self.batch_shape)) * lp).sum(1)).sum(0)


class _MonotoneSpline(torch.distributions.Transform):
    """Pyro's monotone rational-linear spline (Dolatabadi et al. 2020) on batch-shaped inputs,
    with per-row parameters ``w, h, l`` of shape batch + (K,) and ``d`` batch + (K - 1,);
    identity outside [-bound, bound]. Increasing, so cdf/icdf pass through it. (The
    rational-quadratic order's inverse asserts a non-negative discriminant, which float32
    rounding breaks during training; the linear order inverts without a square root.)"""

    domain = constraints.real
    codomain = constraints.real
    bijective = True
    sign = +1

    def __init__(self, w: Tensor, h: Tensor, d: Tensor, lam: Tensor, bound: float) -> None:
        super().__init__(cache_size=0)
        self.w, self.h, self.d, self.lam, self.bound = w, h, d, lam, bound

    def _op(self, x: Tensor, inverse: bool) -> tuple[Tensor, Tensor]:
        from pyro.distributions.transforms.spline import _monotonic_rational_spline

        # Pyro evaluates its bin formulas at every input and overwrites those outside the
        # box afterwards; there a log of zero leaves 0 * inf = NaN in the gradient (seen:
        # a guide fitted to exact posteriors whose grid nodes lie 4-7 scales out had its
        # weights turned into NaN). So the spline sees only inputs inside the box, and the
        # identity outside is applied here.
        b = self.bound
        inside = (x >= -b) & (x <= b)
        y, lad = _monotonic_rational_spline(x.clamp(-b, b), self.w, self.h, self.d, self.lam,
                                            inverse=inverse, bound=b)
        return torch.where(inside, y, x), torch.where(inside, lad, torch.zeros_like(lad))

    def _call(self, x: Tensor) -> Tensor:
        return self._op(x, False)[0]

    def _inverse(self, y: Tensor) -> Tensor:
        return self._op(y, True)[0]

    def log_abs_det_jacobian(self, x: Tensor, y: Tensor) -> Tensor:
        return self._op(x, False)[1]


class SplineNormal(dist.TransformedDistribution):
    """A conditional normalizing flow over a scalar per row: ``mu = loc + scale * g(z)``,
    ``z ~ N(0, 1)``, ``g`` a monotone rational spline with per-row knots (Pyro's spline,
    linear order): bin widths ``w``, heights ``h`` (softmaxed), inner-knot slopes ``d``
    (positive) and bin split points ``lam`` in (0, 1). cdf and icdf pass through the
    bijection; mean and variance by quadrature over z (no sampling noise)."""

    arg_constraints: dict = {}
    _LEGENDRE = 6  # nodes per half-bin (each piece of the rational-linear spline)

    def __init__(self, loc: Tensor, scale: Tensor, w: Tensor, h: Tensor, d: Tensor,
                 lam: Tensor, bound: float = 3.0, validate_args: bool | None = None) -> None:
        self.loc, self.scale = torch.broadcast_tensors(loc, scale)
        self.w, self.h, self.d, self.lam, self.bound = w, h, d, lam, float(bound)
        self._cached_moments: tuple[Tensor, Tensor] | None = None
        base = dist.Normal(torch.zeros_like(self.loc), torch.ones_like(self.loc))
        transforms = [_MonotoneSpline(w, h, d, lam, self.bound),
                      dist.transforms.AffineTransform(self.loc, self.scale)]
        super().__init__(base, transforms, validate_args=validate_args)

    def expand(self, batch_shape: torch.Size, _instance: object = None) -> SplineNormal:
        shape = torch.Size(batch_shape)
        k = self.w.shape[-1]
        return SplineNormal(self.loc.expand(shape), self.scale.expand(shape),
                            self.w.expand(shape + (k,)), self.h.expand(shape + (k,)),
                            self.d.expand(shape + (k - 1,)), self.lam.expand(shape + (k,)),
                            self.bound, validate_args=False)

    def _moments(self) -> tuple[Tensor, Tensor]:
        # g is the identity outside [-B, B], so the tails are analytic; inside, Gauss-Legendre
        # nodes on each piece of the spline, where g is one smooth rational function (one
        # rule across the kinks is poor: Simpson on 257 points was 0.006 sd off)
        if self._cached_moments is not None:
            return self._cached_moments
        import numpy as np

        b, k = self.bound, self.w.shape[-1]
        t, gw = (torch.as_tensor(a, dtype=self.loc.dtype)
                 for a in np.polynomial.legendre.leggauss(self._LEGENDRE))
        # knot positions as Pyro's spline places them (a floor of 1e-3 per bin width)
        widths = 1e-3 + (1 - 1e-3 * k) * self.w
        knots = torch.nn.functional.pad(torch.cumsum(widths, -1), (1, 0))
        knots = -b + 2 * b * knots / knots[..., -1:]
        lo, width = knots[..., :-1], knots[..., 1:] - knots[..., :-1]  # batch + (K,)
        # each bin is two rational pieces, split at the fraction lam of its width
        cut = 0.025 + (1 - 2 * 0.025) * self.lam  # as Pyro bounds lam (min_lambda)
        lo = torch.stack([lo, lo + cut * width], -1).flatten(-2)
        width = torch.stack([cut * width, (1 - cut) * width], -1).flatten(-2)
        z = lo[..., None] + width[..., None] * (t + 1) / 2  # batch + (K, L)
        wts = width[..., None] / 2 * gw * torch.exp(-0.5 * z * z - _LOG_SQRT_2PI)
        z, wts = z.flatten(-2).movedim(-1, 0), wts.flatten(-2).movedim(-1, 0)
        y = self.transforms[0](z)
        bt = torch.tensor(b, dtype=z.dtype)
        tail2 = 2 * (1 - _ndtr(bt)) + 2 * b * torch.exp(-0.5 * bt * bt - _LOG_SQRT_2PI)
        m = (wts * y).sum(0)  # the tails add E[z; |z| > B] = 0
        second = (wts * y * y).sum(0) + tail2  # and E[z^2; |z| > B]
        self._cached_moments = (self.loc + self.scale * m,
                                self.scale**2 * (second - m * m).clamp(min=0))
        return self._cached_moments

    @property
    def mean(self) -> Tensor:
        return self._moments()[0]

    @property
    def variance(self) -> Tensor:
        return self._moments()[1]


class Where1D(dist.TorchDistribution):
    """Row-wise choice between two scalar distributions of the same batch shape: ``a`` where
    ``mask``, else ``b`` (e.g. label-updated Normals for labelled rows, the guide's own
    family elsewhere). Every read-out, cdf and icdf included, selects per row."""

    arg_constraints: dict = {}
    has_rsample = True

    def __init__(self, mask: Tensor, a: dist.Distribution, b: dist.Distribution,
                 validate_args: bool | None = None) -> None:
        self.mask, self.a, self.b = mask, a, b
        super().__init__(b.batch_shape, validate_args=False)

    @constraints.dependent_property(is_discrete=False, event_dim=0)
    def support(self) -> constraints.Constraint:
        return self.b.support

    def expand(self, batch_shape: torch.Size, _instance: object = None) -> Where1D:
        shape = torch.Size(batch_shape)
        return Where1D(self.mask.expand(shape), self.a.expand(shape), self.b.expand(shape))

    def _pick(self, x: Tensor, y: Tensor) -> Tensor:
        return torch.where(self.mask, x, y)

    @property
    def mean(self) -> Tensor:
        return self._pick(self.a.mean, self.b.mean)

    @property
    def variance(self) -> Tensor:
        return self._pick(self.a.variance, self.b.variance)

    def log_prob(self, value: Tensor) -> Tensor:
        return self._pick(self.a.log_prob(value), self.b.log_prob(value))

    def cdf(self, value: Tensor) -> Tensor:
        return self._pick(self.a.cdf(value), self.b.cdf(value))

    def icdf(self, p: Tensor) -> Tensor:
        return self._pick(self.a.icdf(p), self.b.icdf(p))

    def rsample(self, sample_shape: torch.Size = torch.Size()) -> Tensor:
        return self._pick(self.a.rsample(sample_shape), self.b.rsample(sample_shape))

    def entropy(self) -> Tensor:
        return self._pick(self.a.entropy(), self.b.entropy())
