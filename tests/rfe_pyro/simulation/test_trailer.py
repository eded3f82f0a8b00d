"""The tire-trailer scenario: one tire, homogeneous surfaces, fixed slip angles, braking
sweeps of negative slip only, the paper's loads; reproducible; train and test per surface."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from rfe_pyro.evaluation.report import trailer_bins, trailer_section
from rfe_pyro.simulation.dataset import NoiseModel
from rfe_pyro.simulation.trailer import (
    LOADS,
    SLIP_ANGLES_DEG,
    SURFACES,
    TrailerConfig,
    simulate_trailer,
)


@pytest.fixture(scope="module")
def campaign(tire):
    return simulate_trailer(TrailerConfig(sweeps=1, roll_s=0.5, sweep_s=1.0), tire,
                            NoiseModel())


def test_the_campaign_looks_like_the_paper_s(campaign) -> None:
    train, test, runs = campaign
    both = pd.concat([train, test])
    assert (both["kappa_true"] <= 0).all() and (both["kappa_true"] < -0.04).any()
    angles = np.unique(np.round(np.rad2deg(np.abs(both["alpha_true"])), 6))
    assert set(angles) == set(SLIP_ANGLES_DEG)
    assert set(np.unique(both["mu"])) == set(SURFACES.values())
    per_run = both.groupby("run_id").agg(mu=("mu", "nunique"), fz=("Fz_true", "mean"))
    assert (per_run.mu == 1).all()  # homogeneous surfaces
    assert all(min(abs(f - x) for x in LOADS) < 300 for f in per_run.fz)
    assert set(train["maneuver"]) == set(test["maneuver"])  # every surface in both splits
    assert len(runs) == both.run_id.nunique()
    # braking on low friction saturates: |Fx| is of the order of mu * Fz at large slip
    big = both[both["kappa_true"] < -0.2]
    ratio = (big["Fx_true"].abs() / (big["mu"] * big["Fz_true"])).median()
    assert 0.6 < ratio < 1.3  # past the peak and with slip angle, below mu * Fz


def test_same_seed_same_data(tire, campaign) -> None:
    again = simulate_trailer(TrailerConfig(sweeps=1, roll_s=0.5, sweep_s=1.0), tire,
                             NoiseModel())
    pd.testing.assert_frame_equal(campaign[0], again[0])
    other = simulate_trailer(TrailerConfig(seed=1, sweeps=1, roll_s=0.5, sweep_s=1.0), tire,
                             NoiseModel())
    assert not campaign[0]["Fx"].equals(other[0]["Fx"])


@pytest.mark.parametrize(("bias", "passes"), [(0.0, True), (0.05, False)])
def test_trailer_bins_cut_both_ways(campaign, bias: float, passes: bool) -> None:
    from scipy.stats import norm

    test = campaign[1].copy()
    rng = np.random.default_rng(0)
    sd = 0.01
    test["mu_loc"] = test["mu"] + bias + sd * rng.standard_normal(len(test))
    test["mu_scale"] = sd
    test["mu_nll"] = -norm.logpdf(test["mu"], test["mu_loc"], sd)
    bins = trailer_bins(test, float(test["mu"].mean()), float(test["mu"].std()))
    assert len(bins) > 5
    assert bool((bins.mean_abs_error < 0.02).all()) is passes
    assert "0.02" in trailer_section(bins)
