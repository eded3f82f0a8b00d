"""Cross-fitting a learned prior: out of fold, p(mu | state) is over-confident where it
memorized runs and not where the state predicts friction, and the population weight fitted
to its out-of-fold kernels says so both ways."""

from __future__ import annotations

import pytest
import torch

from models import ModelSpec, build_model
from rfe_pyro.data.tensors import TireData
from rfe_pyro.inference.prior_fit import cross_fitted_kernel
from rfe_pyro.nets import Normalizer
from tests.helpers import synthetic

RUNS = 8


def _prior(data: TireData, fold_rates: str = "first"):
    norm = Normalizer(2).fit(data.inputs, data.obs)
    return build_model(ModelSpec(prior="state", prior_args={
        "population_mix": True, "population_fit": "cross_fit", "fold_rates": fold_rates}),
        norm).prior


def _runs_in_bands(n: int = 4000, state_says: bool = False) -> TireData:
    """Each run drives in its own band of loads. ``state_says``: friction follows the load
    in every run (a prior learned on other runs predicts it); otherwise each run has its own
    random friction, which a prior learns in-sample and cannot predict for a new run."""
    d = synthetic(n, runs=RUNS)
    g = torch.Generator().manual_seed(11)
    band = d.run_id.double()
    fz = 2500 + 5000 * (band + torch.rand(n, generator=g, dtype=torch.float64)) / RUNS
    per_run = 0.1 + 0.9 * torch.rand(RUNS, generator=g, dtype=torch.float64)
    mu = ((0.1 + 0.9 * (fz - 2500) / 5000) if state_says else per_run[d.run_id]) + (
        0.02 * torch.randn(n, generator=g, dtype=torch.float64))
    inputs = d.inputs.clone()
    inputs[:, 2] = fz.to(inputs.dtype)
    return TireData(inputs, d.obs, mu.to(d.mu.dtype), d.run_id, d.observe)


def _fit_in_sample(prior, d: TireData) -> None:
    opt = torch.optim.Adam(prior.net.parameters(), lr=1e-2)
    for _ in range(300):
        opt.zero_grad()
        (-prior.label_log_prob(d.inputs, d.mu).mean()).backward()
        opt.step()


@pytest.mark.parametrize("state_says", [False, True])
def test_cross_fitted_weight_is_large_only_where_the_prior_memorized_runs(state_says) -> None:
    d = _runs_in_bands(state_says=state_says)
    prior = _prior(d)
    _fit_in_sample(prior, d)
    in_sample = prior.calibrate(d.inputs, d.mu)["population_weight"]
    stream = torch.get_rng_state()
    kernel, done = cross_fitted_kernel(prior, d.inputs, d.mu, d.run_id, lrs=[1e-2] * 300,
                                       batch_size=512, seed=0)
    assert torch.equal(torch.get_rng_state(), stream)
    assert done["folds"] == RUNS and done["groups"] == RUNS  # leave one run out
    assert bool(torch.isfinite(kernel[0]).all() and (kernel[1] > 0).all())
    res = prior.calibrate(d.inputs, d.mu, kernel)
    assert res["fit"] == "cross_fit" and float(prior.population_weight) == res[
        "population_weight"]
    assert in_sample < 0.05  # in sample, every prior looks right
    if state_says:
        assert res["population_weight"] < 0.1
    else:
        assert res["population_weight"] > 0.5


def test_cross_fit_deals_runs_into_folds_and_skips_unlabelled_rows() -> None:
    d = _runs_in_bands(2000, state_says=True)
    prior = _prior(d)
    mu = torch.where(d.run_id == 3, torch.nan, d.mu)  # one run without labels
    (loc, scale), done = cross_fitted_kernel(prior, d.inputs, mu, d.run_id, lrs=[1e-2] * 20,
                                             batch_size=256, seed=0, folds=3)
    assert done["folds"] == 3 and done["groups"] == RUNS - 1
    assert bool(loc[d.run_id == 3].isnan().all() and loc[d.run_id != 3].isfinite().all())
    again, _ = cross_fitted_kernel(prior, d.inputs, mu, d.run_id, lrs=[1e-2] * 20,
                                   batch_size=256, seed=0, folds=3)
    assert torch.equal(again[0].nan_to_num(), loc.nan_to_num())  # the same seed, the same
    with pytest.raises(ValueError, match="at least two groups"):
        cross_fitted_kernel(prior, d.inputs, torch.where(d.run_id == 0, d.mu, torch.nan),
                            d.run_id, lrs=[1e-2] * 5, batch_size=8, seed=0)
    for lrs in ([], [1e-2, 0.0]):
        with pytest.raises(ValueError, match="lrs needs at least one step, each > 0"):
            cross_fitted_kernel(prior, d.inputs, mu, d.run_id, lrs=lrs, batch_size=8, seed=0)


def test_the_folds_replay_the_runs_learning_rates_step_by_step() -> None:
    from rfe_pyro.inference.prior_fit import run_learning_rates

    # checks every 3 steps; the schedule halved the rate at the second check
    assert run_learning_rates(1e-2, 3, [1e-2, 5e-3, 5e-3], 8) == [1e-2] * 6 + [5e-3] * 2
    assert run_learning_rates(1e-2, 3, [], 4) == [1e-2] * 4  # no check: the first rate
    assert run_learning_rates(1e-2, 2, [4e-3], 5) == [1e-2] * 2 + [4e-3] * 3  # the last holds
    with pytest.raises(ValueError, match="val_every >= 1"):
        run_learning_rates(1e-2, 0, [], 4)
    # the folds take the rates they are given: a schedule that dropped moves their fit
    d = _runs_in_bands(2000, state_says=True)
    prior = _prior(d)
    fits = [cross_fitted_kernel(prior, d.inputs, d.mu, d.run_id, lrs=lrs, batch_size=256,
                                seed=0, folds=3)[0][0]
            for lrs in ([1e-2] * 20, run_learning_rates(1e-2, 5, [1e-3] * 4, 20))]
    assert not torch.equal(fits[0], fits[1])


def test_fold_rates_say_whether_the_folds_replay_the_runs_schedule() -> None:
    from rfe_pyro.inference.prior_fit import calibrate_prior, run_learning_rates

    d = _runs_in_bands(2000, state_says=True)
    val_rows = d.run_id < 2
    data, val = d.subset(torch.nonzero(~val_rows)[:, 0]), d.subset(torch.nonzero(val_rows)[:, 0])
    dropped = run_learning_rates(1e-2, 5, [1e-3] * 4, 20)  # the rate fell at the first check
    res = {}
    for rates in ("first", "schedule"):
        torch.manual_seed(0)  # both priors built alike
        res[rates] = calibrate_prior(_prior(d, rates), val, val.mu, data, data.mu,
                                     schedule=dropped, batch_size=256, seed=3)
        assert res[rates]["fold_rates"] == rates and res[rates]["steps"] == 20
    assert res["first"]["lr_range"] == [1e-2, 1e-2]
    assert res["schedule"]["lr_range"] == [1e-3, 1e-2]
    assert res["first"]["population_weight"] != res["schedule"]["population_weight"]
    with pytest.raises(ValueError, match="at least one step"):
        calibrate_prior(_prior(d), val, val.mu, data, data.mu, schedule=[], batch_size=256,
                        seed=3)
    # "first" is the schedule's first rate throughout, to the bit
    torch.manual_seed(0)
    flat = calibrate_prior(_prior(d, "schedule"), val, val.mu, data, data.mu,
                           schedule=[1e-2] * 20, batch_size=256, seed=3)
    assert flat["population_weight"] == res["first"]["population_weight"]


@pytest.mark.parametrize("held_out_runs", [4, 10])
def test_auto_cross_fits_below_ten_held_out_runs_and_is_then_that_fit_exactly(
        held_out_runs) -> None:
    from rfe_pyro.inference.prior_fit import calibrate_prior, population_fit_for

    d = synthetic(3000, runs=held_out_runs + 6)
    val_rows = d.run_id < held_out_runs
    data, val = d.subset(torch.nonzero(~val_rows)[:, 0]), d.subset(torch.nonzero(val_rows)[:, 0])
    below = held_out_runs < 10
    same = "cross_fit" if below else "held_out"
    res = {}
    for fit in ("auto", same):
        torch.manual_seed(0)  # both priors built alike
        norm = Normalizer(2).fit(d.inputs, d.obs)
        prior = build_model(ModelSpec(prior="state", prior_args={
            "population_mix": True, "population_fit": fit}), norm).prior
        folds, rule = population_fit_for(prior, val)
        if fit == "auto":
            assert folds == ("runs" if below else None)
            assert rule["rule"] == (f"auto: {held_out_runs} held-out runs, "
                                    f"{'fewer than' if below else 'at least'} 10")
        else:
            assert rule == {}
        res[fit] = calibrate_prior(prior, val, val.mu, data, data.mu,
                                   schedule=[1e-2] * 30, batch_size=256, seed=3)
    auto = res.pop("auto")
    assert auto.pop("rule").startswith("auto:")
    auto.pop("seconds", None), res[same].pop("seconds", None)
    assert auto == res[same] and auto["fit"] == same  # the same weight, to the bit
