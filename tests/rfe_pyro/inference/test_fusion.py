"""The fusion filter on synthetic logs with a known friction step: it crosses to the new
level, its intervals cover the truth when the per-sample terms are right, and they do not
when the terms are biased (the check cuts both ways).

Coverage is counted across independent sequences at fixed times: along one sequence the
filter's errors are strongly correlated, so the share of rows covered in a single run says
little."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from rfe_pyro.inference.fusion import FusionConfig, fuse

#: untempered, no shared error (the synthetic samples are independent given mu)
EXACT = FusionConfig(drift=0.01, hazard=0.05, temper=1.0, floor=0.0)
N, STEP = 1500, 7.5  # 15 s at 100 Hz, friction 0.8 then 0.3 from 7.5 s


def _sequence(seed: int, bias: float = 0.0, sd: float = 0.25,
              config: FusionConfig = EXACT):
    """Each sample's likelihood term is N(centre; mu, sd^2), centre ~ N(mu + bias, sd^2)."""
    rng = np.random.default_rng(seed)
    t = np.arange(N) / 100.0
    mu = np.where(t < STEP, 0.8, 0.3)
    centre = mu + bias + sd * rng.standard_normal(N)
    g = config.points()
    return t, mu, -0.5 * ((g[None] - centre[:, None]) / sd) ** 2, -0.5 * ((g - 0.55) / 0.3) ** 2


def _coverage(bias: float = 0.0, config: FusionConfig = EXACT, runs: int = 100):
    at = {"before": 700, "after": 1450}  # 7.0 s and 14.5 s
    inside = {k: 0 for k in at}
    crossing = []
    for seed in range(runs):
        t, mu, ll, lp = _sequence(seed, bias, config=config)
        out, _ = fuse(ll, t, lp, config)
        for k, i in at.items():
            inside[k] += int(out["q05"][i] <= mu[i] <= out["q95"][i])
        near = np.flatnonzero((t >= STEP) & (np.abs(out["mean"] - 0.3) < 0.05))
        crossing.append(t[near[0]] - STEP if near.size else np.inf)
    return {k: v / runs for k, v in inside.items()}, np.array(crossing)


def test_fused_intervals_cover_the_truth_and_the_mean_crosses_the_step() -> None:
    cover, crossing = _coverage()
    assert 0.8 <= cover["before"] <= 0.98 and 0.8 <= cover["after"] <= 0.98, cover
    assert np.median(crossing) < 2.0 and np.all(np.isfinite(crossing))


def test_biased_terms_give_intervals_that_miss() -> None:
    cover, _ = _coverage(bias=0.05, runs=30)
    assert cover["before"] < 0.5 and cover["after"] < 0.5, cover


@pytest.mark.parametrize("steps", [0.3, 0.8, 2.5])
def test_the_random_walk_adds_its_variance_even_below_one_grid_step(steps: float) -> None:
    # skipping steps below a grid cell would leave a filter on a fine grid with no drift
    from rfe_pyro.inference.fusion import _predict

    cfg = FusionConfig(drift=0.01, hazard=0.0)
    g = cfg.points()
    spacing = g[1] - g[0]
    p = np.zeros(len(g))
    p[len(g) // 2] = 1.0
    dt = (steps * spacing / cfg.drift) ** 2
    out = _predict(p, p, dt, cfg, spacing)
    var = out @ g**2 - (out @ g) ** 2
    assert var == pytest.approx((cfg.drift**2) * dt, rel=0.02)


def test_chunks_carry_the_filter_state() -> None:
    t, mu, ll, lp = _sequence(1)
    whole, _ = fuse(ll, t, lp, EXACT)
    a, state = fuse(ll[:803], t[:803], lp, EXACT)  # mid-block: the state carries the count
    b, _ = fuse(ll[803:], t[803:], lp, EXACT, state)
    assert np.allclose(np.concatenate([a["mean"], b["mean"]]), whole["mean"])


def test_tempering_widens_the_fused_posterior() -> None:
    t, mu, ll, lp = _sequence(2)
    full, _ = fuse(ll, t, lp, EXACT)
    tempered, _ = fuse(ll, t, lp, FusionConfig(drift=0.01, hazard=0.05, temper=0.1, floor=0.0))
    assert tempered["sd"][400:700].mean() > 2 * full["sd"][400:700].mean()


@pytest.mark.parametrize("bad", [{"temper": 0.0}, {"drift": -1.0}, {"block": 0},
                                 {"low": 1.0, "high": 0.5}])
def test_bad_settings_are_refused(bad: dict) -> None:
    with pytest.raises(ValueError):
        FusionConfig(**bad)


def test_the_floor_widens_what_is_reported_not_the_filter() -> None:
    t, mu, ll, lp = _sequence(3)
    plain, s0 = fuse(ll, t, lp, EXACT)
    floored, s1 = fuse(ll, t, lp, replace(EXACT, floor=0.05))
    # the reported sd gains the floor's variance; the filter's state is the same
    late = slice(400, 700)
    assert np.allclose(floored["sd"][late] ** 2, plain["sd"][late] ** 2 + 0.05**2, rtol=0.02)
    assert np.allclose(floored["mean"][late], plain["mean"][late], atol=1e-3)
    assert np.array_equal(s0.log_post, s1.log_post)
