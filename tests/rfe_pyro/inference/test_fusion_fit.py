"""Fitting the fusion filter's settings: the fast score agrees with what ``fuse`` reports,
and the fit cuts both ways on synthetic roads whose samples share an error (the untempered
filter's intervals miss, the fitted ones cover on fresh roads), with the rule's fallback."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pandas as pd
import pytest

from rfe_pyro.data.tensors import TireData
from rfe_pyro.inference.fusion import FusionConfig, filtered, fuse
from rfe_pyro.inference.fusion_fit import (
    FusionCandidates,
    FusionFit,
    Sequence,
    check_fusion_fit,
    choose_setting,
    run_fusion_fit,
    score_fusion,
    validation_log,
)

N, SD = 600, 0.2  # 6 s at 100 Hz; each sample's term is N(centre; mu, SD^2)
BASE = FusionConfig(drift=0.01, hazard=0.05)
SMALL = FusionCandidates(temper=(0.03, 0.1, 0.3, 1.0), drift=(0.01,), hazard=(0.05,),
                         floor=(0.0, 0.03, 0.06, 0.1))


def _roads(seed: int, n: int, shared: float = 0.06, rho: float = 0.9) -> list[Sequence]:
    """Roads of constant mu whose samples' centres share an error b ~ N(0, shared^2) and an
    AR(1) noise of correlation ``rho`` (each sample alone is close to calibrated)."""
    rng = np.random.default_rng(seed)
    g = BASE.points()
    seqs = []
    for _ in range(n):
        mu = rng.uniform(0.2, 1.0)
        e = np.empty(N)
        e[0] = rng.standard_normal()
        for i in range(1, N):
            e[i] = rho * e[i - 1] + np.sqrt(1 - rho**2) * rng.standard_normal()
        centre = mu + shared * rng.standard_normal() + SD * e
        ll = -0.5 * ((g[None] - centre[:, None]) / SD) ** 2
        seqs.append(Sequence(ll, np.arange(N) / 100.0, np.full(N, mu)))
    return seqs


LOG_PRIOR = -0.5 * ((BASE.points() - 0.55) / 0.3) ** 2


def test_the_score_is_what_fuse_reports() -> None:
    seqs = _roads(0, 3)
    cfg = replace(BASE, temper=0.3, floor=0.05)
    s = score_fusion(seqs, LOG_PRIOR, replace(cfg, floor=0.0), (0.05,))[0]
    inside, err, logd = [], [], []
    grid, k = cfg.points(), cfg.floor_kernel()
    for q in seqs:
        out, _ = fuse(q.log_lik, q.t, LOG_PRIOR, cfg)
        inside.append((out["q05"] <= q.mu) & (q.mu <= out["q95"]))
        err.append(np.abs(out["mean"] - q.mu))
        # the straightforward way: the whole convolved density, the mass of mu's grid cell
        for i, post, _ in filtered(q.log_lik, q.t, LOG_PRIOR, cfg):
            p = post @ k
            p /= p.sum(1, keepdims=True)
            j1 = np.searchsorted(grid, q.mu[i:i + len(post)])
            logd.append(np.log(p[np.arange(len(p)), j1] / (grid[1] - grid[0])))
    assert s.coverage_90 == pytest.approx(np.concatenate(inside).mean(), abs=2 / (3 * N))
    assert s.mae == pytest.approx(np.concatenate(err).mean(), rel=1e-9)
    assert s.log_score == pytest.approx(np.concatenate(logd).mean(), rel=1e-9)


def test_rows_without_mu_are_filtered_and_not_scored() -> None:
    # the filter runs over every row (a row's evidence does not need its label), and each
    # score is a mean over the rows with mu: the two halves' sums make the whole's
    seqs = _roads(1, 3)
    cfg = replace(BASE, temper=0.3)
    rng = np.random.default_rng(0)
    half = [rng.random(N) < 0.5 for _ in seqs]

    def masked(keep_first: bool) -> list[Sequence]:
        return [replace(q, mu=np.where(h == keep_first, q.mu, np.nan))
                for q, h in zip(seqs, half, strict=True)]

    whole = score_fusion(seqs, LOG_PRIOR, cfg, (0.0, 0.05))
    a = score_fusion(masked(True), LOG_PRIOR, cfg, (0.0, 0.05))
    b = score_fusion(masked(False), LOG_PRIOR, cfg, (0.0, 0.05))
    na = sum(int(h.sum()) for h in half)
    for w, x, y in zip(whole, a, b, strict=True):
        for key in ("log_score", "coverage_50", "coverage_90", "mae"):
            total = getattr(x, key) * na + getattr(y, key) * (3 * N - na)
            assert getattr(w, key) * 3 * N == pytest.approx(total, rel=1e-9)
    assert a[0].log_score != pytest.approx(b[0].log_score)  # the halves differ: a real split
    fit = run_fusion_fit(masked(True), LOG_PRIOR, SMALL, BASE)
    assert (fit.rows, fit.sequences) == (na, 3)
    # a road without any label is filtered and counts as no fitting sequence
    unlabelled = [*masked(True)[:2], replace(seqs[2], mu=np.full(N, np.nan))]
    fit = run_fusion_fit(unlabelled, LOG_PRIOR, SMALL, BASE)
    assert (fit.rows, fit.sequences) == (int(half[0].sum() + half[1].sum()), 2)


def test_the_fit_covers_fresh_roads_where_the_untempered_filter_does_not() -> None:
    # roads, not rows, are the independent units: 100 to fit, 200 fresh (90 % coverage of
    # 200 roads has a standard error of about 2 points)
    fit = run_fusion_fit(_roads(1, 100), LOG_PRIOR, SMALL, BASE)
    fresh = _roads(2, 200)
    chosen = score_fusion(fresh, LOG_PRIOR, replace(fit.best, floor=0.0), (fit.best.floor,))[0]
    naive = score_fusion(fresh, LOG_PRIOR, replace(BASE, temper=1.0), (0.0,))[0]
    assert fit.covered and fit.best.floor > 0 and fit.best.temper < 1
    assert check_fusion_fit(chosen), chosen
    assert not check_fusion_fit(naive) and naive.coverage_90 < 0.7, naive
    # and the fit is what was scored: its choice covers on the fitting roads
    best = fit.best_score()
    assert best.coverage_50 >= 0.5 and best.coverage_90 >= 0.9


def test_the_rules_and_their_fallback() -> None:
    fit = run_fusion_fit(_roads(1, 10), LOG_PRIOR, SMALL, BASE)
    top, _ = choose_setting(fit.scores, "log_score")
    assert top.log_score == max(s.log_score for s in fit.scores)
    # with no covering candidate the covering rule falls back to the best log score, and says so
    narrow = run_fusion_fit(_roads(1, 10), LOG_PRIOR,
                            replace(SMALL, temper=(1.0,), floor=(0.0,)), BASE)
    assert not narrow.covered and narrow.best.temper == 1.0
    # a margin asks for more coverage: the pick covers by it, and too large a margin falls back
    need = 0.9 + 0.5 * np.sqrt(0.09 / fit.sequences)
    safe, covered = choose_setting(fit.scores, "covering", 0.5, fit.sequences)
    assert covered and safe.coverage_90 >= need and safe.log_score <= fit.best_score().log_score
    assert not choose_setting(fit.scores, "covering", 100.0, fit.sequences)[1]
    with pytest.raises(ValueError, match="margin"):
        run_fusion_fit(_roads(1, 2), LOG_PRIOR, SMALL, BASE, margin=-1)
    with pytest.raises(ValueError, match="rule"):
        run_fusion_fit(_roads(1, 2), LOG_PRIOR, SMALL, BASE, rule="best")
    assert FusionFit.from_dict(fit.to_dict()) == fit
    older = {k: v for k, v in fit.to_dict().items() if k != "margin"}  # before --margin
    assert FusionFit.from_dict(older).margin == 0.0


@pytest.mark.parametrize("bad", [{"temper": ()}, {"temper": (0.0,)}, {"floor": (-0.1,)}])
def test_bad_candidates_are_refused(bad: dict) -> None:
    with pytest.raises(ValueError):
        FusionCandidates(**bad)


def test_validation_log_is_the_training_split() -> None:
    rng = np.random.default_rng(0)
    df = pd.DataFrame({"run_id": np.repeat(np.arange(20), 5), "kappa": rng.normal(size=100),
                       "alpha": 0.0, "Fz": 4000.0, "Fx": 0.0, "Fy": 0.0, "mu": 0.5})
    cfg = {"val_fraction": 0.15, "seed": 3}
    _, val = TireData.from_frame(df, ("Fx", "Fy")).split_runs(0.15, seed=3)
    got = validation_log(df, cfg)
    assert sorted(got["run_id"].unique()) == sorted(np.unique(val.run_id.numpy()))
    assert len(got) == len(val)
    with pytest.raises(ValueError, match="validation"):
        validation_log(df, {"val_fraction": 0.0, "seed": 0})


def test_validation_log_holds_out_the_same_runs_when_they_have_names() -> None:
    rng = np.random.default_rng(0)
    df = pd.DataFrame({"run_id": np.repeat(np.arange(20), 5), "kappa": rng.normal(size=100),
                       "alpha": 0.0, "Fz": 4000.0, "Fx": 0.0, "Fy": 0.0, "mu": 0.5})
    cfg = {"val_fraction": 0.15, "seed": 3}
    named = df.assign(run_id="run " + df["run_id"].astype(str))
    got, want = validation_log(named, cfg), validation_log(df, cfg)
    assert got["run_id"].tolist() == ("run " + want["run_id"].astype(str)).tolist()
