"""The guide families' distributions: their own read-outs agree with integrals of their
density, and their reparameterized draws carry the right gradients."""

from __future__ import annotations

import pyro.distributions as dist
import pytest
import torch

from rfe_pyro.distributions import NormalMixture1D, SplineNormal, TruncatedNormal, Where1D


def _mixture(n: int = 6, k: int = 3) -> NormalMixture1D:
    g = torch.Generator().manual_seed(1)
    return NormalMixture1D(torch.randn(n, k, generator=g, dtype=torch.float64),
                           torch.randn(n, k, generator=g, dtype=torch.float64),
                           0.2 + torch.rand(n, k, generator=g, dtype=torch.float64))


def _spline(n: int = 6, k: int = 8, spread: float = 1.0) -> SplineNormal:
    g = torch.Generator().manual_seed(2)
    r = lambda *s: spread * torch.randn(*s, generator=g, dtype=torch.float64)  # noqa: E731
    return SplineNormal(r(n), 0.1 + torch.rand(n, generator=g, dtype=torch.float64),
                        torch.softmax(r(n, k), -1), torch.softmax(r(n, k), -1),
                        torch.nn.functional.softplus(r(n, k - 1)), torch.sigmoid(r(n, k)))


def _grid_moments(q, lo: float = -25.0, hi: float = 25.0, points: int = 400_001):
    x = torch.linspace(lo, hi, points, dtype=torch.float64)[:, None]
    f = q.log_prob(x.expand(-1, q.batch_shape[0])).exp() * ((hi - lo) / (points - 1))
    mass = f.sum(0)
    m = (f * x).sum(0) / mass
    return mass, m, ((f * (x - m) ** 2).sum(0) / mass).sqrt()


@pytest.mark.parametrize("make", [_mixture, _spline], ids=["mixture", "spline"])
def test_density_integrates_to_one_and_moments_match_it(make) -> None:
    q = make()
    mass, m, s = _grid_moments(q)
    assert torch.allclose(mass, torch.ones_like(mass), atol=1e-4)
    assert torch.allclose(q.mean, m, atol=1e-4 * float(s.max()))
    assert torch.allclose(q.stddev, s, rtol=1e-3)


@pytest.mark.parametrize("make", [_mixture, _spline], ids=["mixture", "spline"])
def test_icdf_inverts_cdf(make) -> None:
    q = make()
    p = torch.tensor([1e-4, 0.05, 0.5, 0.95, 0.9999], dtype=torch.float64)[:, None]
    x = q.icdf(p.expand(-1, q.batch_shape[0]))
    assert torch.allclose(q.cdf(x), p.expand_as(x), atol=1e-7)
    assert (x.diff(dim=0) > 0).all()


def test_spline_with_zero_outputs_is_the_base_normal() -> None:
    n, k = 4, 8
    loc, scale = torch.linspace(0.2, 0.9, n), torch.full((n,), 0.1)
    d = torch.nn.functional.softplus(torch.full((n, k - 1), 0.5413))  # slope 1
    q = SplineNormal(loc, scale, torch.full((n, k), 1 / k), torch.full((n, k), 1 / k), d,
                     torch.full((n, k), 0.5))
    x = loc + scale * torch.linspace(-4, 4, 9)[:, None]
    assert torch.allclose(q.log_prob(x), dist.Normal(loc, scale).log_prob(x), atol=1e-3)
    assert torch.allclose(q.mean, loc, atol=1e-4) and torch.allclose(q.stddev, scale, rtol=1e-3)


def test_spline_moments_would_fail_with_one_rule_across_bins() -> None:
    # the per-bin Gauss-Legendre rule matters: with 2 nodes per bin, extreme knots are off
    q = _spline(200, spread=2.0)
    exact = q.mean
    coarse = _spline(200, spread=2.0)
    coarse._LEGENDRE = 2
    assert (coarse.mean - exact).abs().max() > 0.1 * float(q.stddev.min())


def test_mixture_rsample_gradients_are_those_of_the_mean() -> None:
    # d E[x] / d loc_k = w_k and d E[x] / d logits through the implicit reparameterization;
    # without pathwise gradients through the weights the second check fails
    logits = torch.tensor([[0.3, -0.5, 0.1]], dtype=torch.float64, requires_grad=True)
    loc = torch.tensor([[-1.0, 0.5, 2.0]], dtype=torch.float64, requires_grad=True)
    scale = torch.tensor([[0.4, 0.3, 0.6]], dtype=torch.float64)
    NormalMixture1D(logits, loc, scale).rsample((400_000,)).mean().backward()
    mc_logits, mc_loc = logits.grad.clone(), loc.grad.clone()
    logits.grad = loc.grad = None
    NormalMixture1D(logits, loc, scale).mean.sum().backward()
    assert torch.allclose(mc_loc, loc.grad, atol=0.01)
    assert torch.allclose(mc_logits, logits.grad, atol=0.02)
    assert logits.grad.abs().max() > 0.2  # the check has something to see


def test_where_selects_rows() -> None:
    a = dist.Normal(torch.zeros(4), torch.ones(4))
    b = TruncatedNormal(torch.full((4,), 0.5), torch.full((4,), 0.2), 0.0, 1.0)
    mask = torch.tensor([True, False, True, False])
    q = Where1D(mask, a, b)
    x = torch.full((4,), 0.3)
    assert torch.equal(q.log_prob(x), torch.where(mask, a.log_prob(x), b.log_prob(x)))
    assert torch.equal(q.icdf(torch.full((4,), 0.9)),
                       torch.where(mask, a.icdf(torch.full((4,), 0.9)),
                                   b.icdf(torch.full((4,), 0.9))))
    assert q.expand((3, 4)).sample().shape == (3, 4)



def test_spline_gradient_is_zero_outside_its_box() -> None:
    # Pyro's spline evaluates its bin formulas at every input and overwrites those outside
    # the box; at this input (a row of a guide fitted to exact posteriors, float32) that
    # left a NaN gradient, which turned the guide's weights into NaN. Outside the box the
    # spline is the identity, so the log-Jacobian's gradient there is exactly zero.
    from pathlib import Path

    from rfe_pyro.distributions import _MonotoneSpline

    case = torch.load(Path(__file__).parents[1] / "data" / "spline_nan_case.pt")
    spline = _MonotoneSpline(case["w"], case["h"], case["d"], case["lam"], bound=3.0)
    z = case["z"].clone().requires_grad_(True)
    spline.log_abs_det_jacobian(z, spline(z)).sum().backward()
    assert spline(z).item() == z.item()
    assert z.grad.item() == 0.0


def _spread_mixture(g: torch.Generator, n: int, width: float, dtype) -> NormalMixture1D:
    """n rows of 6 components spread over about 4 units, scales up to ``width``."""
    return NormalMixture1D(2 * torch.randn(n, 6, generator=g).to(dtype),
                           torch.rand(n, 6, generator=g).to(dtype),
                           (0.005 + width * torch.rand(n, 6, generator=g)).to(dtype))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_mixture_icdf_stops_at_the_bisection_s_fixed_point(dtype) -> None:
    # the early exit must give the bits of all 60 steps (here done by hand, no exit)
    g = torch.Generator().manual_seed(3)
    n = 500
    q = _spread_mixture(g, n, 0.1, dtype)
    p = torch.rand(7, n, generator=g).to(dtype)
    comp = q.loc + q.scale * torch.special.ndtri(p[..., None].clamp(1e-12, 1 - 1e-12))
    lo, hi = comp.min(-1).values, comp.max(-1).values
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        below = q.cdf(mid) < p
        lo, hi = torch.where(below, mid, lo), torch.where(below, hi, mid)
    assert torch.equal(q.icdf(p), 0.5 * (lo + hi))


@pytest.mark.parametrize(("dtype", "width", "spread"), [
    (torch.float32, 0.3, 1.0), (torch.float32, 0.01, 1.0), (torch.float32, 0.001, 3.0),
    (torch.float64, 0.3, 1.0), (torch.float64, 0.001, 3.0)])
def test_mixture_quantiles_at_constant_levels_are_its_icdf_to_the_bracket_s_bound(
        dtype, width, spread) -> None:
    # the export's path (a number for the bracket, 32 steps, no early stop) on smooth and
    # on spiky mixtures: within (hi - lo) / 2**33 of icdf's fixed point on every row (the
    # same choices step by step) but for the rounding of the midpoints; in float64 the
    # bracket's z may differ from ndtri's in its last bit, so an ulp of the bracket beside
    n = 500
    g = torch.Generator().manual_seed(4)
    q = NormalMixture1D(2 * torch.randn(n, 6, generator=g).to(dtype),
                        spread * torch.randn(n, 6, generator=g).to(dtype),
                        (width * (0.1 + torch.rand(n, 6, generator=g))).to(dtype))
    levels = (0.01, 0.05, 0.5, 0.95, 0.99)
    got = q.quantiles(levels)
    assert got.shape == (len(levels), n) and got.dtype == dtype
    for level, row in zip(levels, got, strict=True):
        p = torch.full((n,), level, dtype=dtype)
        comp = q.loc + q.scale * torch.special.ndtri(p[:, None])
        want = q.icdf(p)
        bound = (comp.max(-1).values - comp.min(-1).values) * 2.0**-33
        # the midpoints round to the dtype's spacing at the quantile: two ulps beside
        ulps = 2 * torch.finfo(dtype).eps * want.abs()
        if dtype == torch.float64:
            ulps = ulps + 4 * torch.finfo(dtype).eps * comp.abs().max(-1).values
        assert ((row - want).abs() <= bound + ulps).all()
    for bad in ((0.0,), (0.5, 1.0), ()):
        with pytest.raises(ValueError, match="levels"):
            q.quantiles(bad)


def test_mixture_quantiles_with_fewer_steps_miss_the_bound(monkeypatch) -> None:
    # the check above can fail: 20 steps leave 2**-21 of the bracket
    monkeypatch.setattr(NormalMixture1D, "_QUANTILE_STEPS", 20)
    q = _spread_mixture(torch.Generator().manual_seed(4), 500, 0.3, torch.float32)
    p = torch.full((500,), 0.95)
    comp = q.loc + q.scale * torch.special.ndtri(p[:, None])
    want = q.icdf(p)
    bound = (comp.max(-1).values - comp.min(-1).values) * 2.0**-33
    ulps = 2 * torch.finfo(torch.float32).eps * want.abs()
    assert ((q.quantiles((0.95,))[0] - want).abs() > bound + ulps).any()
