"""The fusion filter on synthetic logs with a known friction step: it crosses to the new
level, its intervals cover the truth when the per-sample terms are right, and they do not
when the terms are biased (the check cuts both ways).

Coverage is counted across independent sequences at fixed times: along one sequence the
filter's errors are strongly correlated, so the share of rows covered in a single run says
little."""

from __future__ import annotations

import math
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
                                 {"low": 1.0, "high": 0.5}, {"temper_rate_hz": 0.0},
                                 {"drift": math.nan}, {"hazard": math.nan},
                                 {"hazard": math.inf}, {"floor": math.inf},
                                 {"high": math.inf}])
def test_bad_settings_are_refused(bad: dict) -> None:
    # NaN passed every comparison and filtered to NaN answers; inf hazard times a zero step
    # is NaN too (stop 57)
    with pytest.raises(ValueError):
        FusionConfig(**bad)


@pytest.mark.parametrize("drift", [0.6, 2.5, 1e9])
def test_a_walk_wider_than_the_grid_is_cut_at_its_edge_with_the_same_answer(drift) -> None:
    # a kernel past the grid's width only meets mass that is dropped: it had raised (numpy's
    # "same" convolution keeps the longer length) or asked for terabytes (stop 57)
    from rfe_pyro.inference.fusion import _predict

    cfg = FusionConfig(drift=drift, hazard=0.0, grid=41)
    g = cfg.points()
    spacing = g[1] - g[0]
    p = np.exp(-0.5 * ((g - 0.4) / 0.1) ** 2)
    p /= p.sum()
    out = _predict(p, p, 1.0, cfg, spacing)
    sd = drift / spacing  # in grid steps; the uncut kernel, on lags up to the grid's width
    lags = np.arange(-(len(g) - 1), len(g))
    k = np.exp(-0.5 * (lags / sd) ** 2)
    want = np.array([sum(p[j] * k[i - j + len(g) - 1] for j in range(len(g)))
                     for i in range(len(g))])
    assert np.allclose(out, want / want.sum(), rtol=1e-10, atol=1e-15)
    t, mu, ll, lp = _sequence(4, config=cfg)
    fused, _ = fuse(ll[:400], t[:400], lp, replace(cfg, hazard=0.05))
    assert np.isfinite(fused["mean"]).all() and np.isfinite(fused["q95"]).all()


def test_a_floor_wider_than_the_grid_is_the_same_as_at_the_grids_width() -> None:
    cfg = FusionConfig(grid=41)
    t, mu, ll, lp = _sequence(5, config=cfg)
    wide, _ = fuse(ll[:300], t[:300], lp, replace(cfg, floor=1e9))
    at_width, _ = fuse(ll[:300], t[:300], lp, replace(cfg, floor=1e3))
    assert np.allclose(wide["mean"], at_width["mean"]) and np.isfinite(wide["sd"]).all()


def test_the_floor_widens_what_is_reported_not_the_filter() -> None:
    t, mu, ll, lp = _sequence(3)
    plain, s0 = fuse(ll, t, lp, EXACT)
    floored, s1 = fuse(ll, t, lp, replace(EXACT, floor=0.05))
    # the reported sd gains the floor's variance; the filter's state is the same
    late = slice(400, 700)
    assert np.allclose(floored["sd"][late] ** 2, plain["sd"][late] ** 2 + 0.05**2, rtol=0.02)
    assert np.allclose(floored["mean"][late], plain["mean"][late], atol=1e-3)
    assert np.array_equal(s0.log_post, s1.log_post)


def test_the_temper_is_per_second_at_any_rate() -> None:
    from rfe_pyro.inference.fusion import sample_step

    cfg = FusionConfig(temper=0.03)
    assert cfg.term_power(0.01) == 0.03 and cfg.term_power(0.01 + 1e-12) == 0.03  # jitter
    assert cfg.term_power(0.001) == pytest.approx(0.003) and cfg.term_power(None) == 0.03
    assert cfg.term_power(0.1) == pytest.approx(0.3) and cfg.term_power(2.0) == 1.0  # capped
    # the step between instants: several wheels at one instant share a vehicle's filter
    assert sample_step(np.repeat(np.arange(50) / 100.0, 4)) == pytest.approx(0.01)
    assert sample_step(np.zeros(3)) is None


def test_a_log_at_ten_times_the_rate_fuses_to_the_same_posterior() -> None:
    # the 100 Hz sequence logged at 1 kHz: each sample's term ten times, 1 ms apart (errors
    # that consecutive samples share, which no rate averages out). Tempered per second, the
    # fused posterior at each 100 Hz instant is the 100 Hz one; tempered per sample as at
    # 100 Hz (the reading before), it is about sqrt(10) times too narrow
    cfg = FusionConfig(drift=0.01, hazard=0.05, temper=0.1, floor=0.0, block=1)
    t, mu, ll, lp = _sequence(4, config=cfg)
    slow, _ = fuse(ll, t, lp, cfg)
    fast_t = (np.arange(10 * N) / 1000.0)
    fast_ll = np.repeat(ll, 10, axis=0)
    at = np.arange(9, 10 * N, 10)  # the last 1 kHz sample of each 10 ms
    fast, _ = fuse(fast_ll, fast_t, lp, cfg)
    before, _ = fuse(fast_ll, fast_t, lp, replace(cfg, temper_rate_hz=1000.0))
    ratio = fast["sd"][at][100:] / slow["sd"][100:]
    assert np.median(ratio) == pytest.approx(1.0, abs=0.05), np.median(ratio)
    assert np.median(before["sd"][at][100:] / slow["sd"][100:]) < 0.6  # 0.43 here
    # split into chunks anywhere, the step is carried with the state
    a, state = fuse(fast_ll[:803], fast_t[:803], lp, cfg)
    b, _ = fuse(fast_ll[803:], fast_t[803:], lp, cfg, state)
    assert state.step == pytest.approx(0.001)
    assert np.allclose(np.concatenate([a["mean"], b["mean"]]), fast["mean"])


@pytest.mark.parametrize("block", [1, 8, 25])
def test_the_process_spans_the_time_within_a_block(block: int) -> None:
    # no evidence, no change points: the random walk alone widens the prior's variance by
    # drift^2 per second whatever the block (each step spans the time since the last; the
    # filter before stop 56 left a block's own time out: a variance growth block times
    # too slow, which drift and hazard then meant)
    from rfe_pyro.inference.fusion import _points

    cfg = FusionConfig(drift=0.05, hazard=0.0, temper=1.0, floor=0.0, block=block)
    g = _points(cfg)
    t = np.arange(1000) / 100.0
    out, _ = fuse(np.zeros((len(t), len(g))), t, -0.5 * ((g - 0.7) / 0.05) ** 2, cfg)
    starts = np.arange(0, len(t), block)[1:]  # each block's rows are at its first row's time
    np.testing.assert_allclose(out["sd"][starts] ** 2, 0.05**2 + 0.05**2 * t[starts],
                               rtol=0.02)
    # split into chunks anywhere, mid-block, the same
    a, state = fuse(np.zeros((333, len(g))), t[:333], -0.5 * ((g - 0.7) / 0.05) ** 2, cfg)
    b, _ = fuse(np.zeros((len(t) - 333, len(g))), t[333:], -0.5 * ((g - 0.7) / 0.05) ** 2,
                cfg, state)
    np.testing.assert_allclose(np.concatenate([a["sd"], b["sd"]]), out["sd"], rtol=1e-12)


def test_wheels_sampled_in_turn_weigh_as_wheels_sampled_together() -> None:
    from rfe_pyro.inference.fusion import sample_step

    t = np.repeat(np.arange(50) / 100.0, 4)
    wheel = np.tile(np.arange(4), 50)
    turn = t + 0.0025 * wheel  # a quarter step apart, in time order
    assert sample_step(turn) == pytest.approx(0.0025)  # the sequence's own: a quarter
    assert sample_step(turn, wheel) == pytest.approx(0.01) == sample_step(t, wheel)
    cfg = FusionConfig(temper=0.1)
    g = cfg.points()
    rng = np.random.default_rng(3)
    centre = 0.6 + 0.25 * rng.standard_normal(len(t))
    ll, lp = -0.5 * ((g[None] - centre[:, None]) / 0.25) ** 2, -0.5 * ((g - 0.55) / 0.3) ** 2
    together, _ = fuse(ll, t, lp, cfg, sources=wheel)
    in_turn, _ = fuse(ll, turn, lp, cfg, sources=wheel)
    one_source, _ = fuse(ll, turn, lp, cfg)  # each sample a quarter of a wheel's weight
    late = slice(100, None)
    assert np.median(in_turn["sd"][late] / together["sd"][late]) == pytest.approx(1, abs=0.01)
    assert np.median(one_source["sd"][late] / together["sd"][late]) > 1.3


def test_a_pause_within_a_block_starts_a_block_of_its_own() -> None:
    # a drive paused for 100 s mid-block: the rows after it are not fused with the road
    # before it (they were, unforgotten, until the next block); at the default hazard the
    # first row after the pause is as a fresh filter's first row
    cfg = FusionConfig(temper=1.0, floor=0.0)
    t, mu, ll, lp = _sequence(5, config=cfg)
    at = 703  # mid-block (blocks of 8 from row 0)
    t = np.where(np.arange(N) >= at, t + 100.0, t)
    out, _ = fuse(ll, t, lp, cfg)
    fresh, _ = fuse(ll[at:], t[at:], lp, cfg)
    assert out["sd"][at] == pytest.approx(fresh["sd"][0], rel=0.01)
    assert out["sd"][at] > 3 * out["sd"][at - 1]  # the road before it forgotten
    # in chunks split anywhere, at the pause too, the same
    for cut in (at, at - 2, at + 3, 100):
        a, state = fuse(ll[:cut], t[:cut], lp, cfg)
        b, _ = fuse(ll[cut:], t[cut:], lp, cfg, state)
        np.testing.assert_allclose(np.concatenate([a["sd"], b["sd"]]), out["sd"], rtol=1e-12)
