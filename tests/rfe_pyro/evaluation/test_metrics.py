"""Every check cuts both ways: calibrated posteriors pass, biased or mis-dispersed ones fail."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy import stats

from rfe_pyro.evaluation import metrics as M
from rfe_pyro.references.oracle import discrete_bayes, exact_posterior, grid_read_outs


def _gaussian_case(n=20000, bias=0.0, sd_factor=1.0, seed=0):
    rng = np.random.default_rng(seed)
    loc = rng.uniform(0.2, 0.9, n)
    scale = rng.uniform(0.02, 0.2, n)
    y = loc + scale * rng.standard_normal(n)  # the truth is drawn from the posterior
    return y, loc + bias * scale, scale * sd_factor


def test_calibrated_gaussian_scores_nominal_coverage() -> None:
    y, loc, scale = _gaussian_case()
    res = M.run_calibration(M.gaussian_pit(y, loc, scale))
    for lv, c in res.coverage.items():
        assert abs(c - lv) < 0.01
    assert res.max_abs_error < 0.015 and res.ks_pvalue > 0.01
    assert M.check_calibration(res).passed


@pytest.mark.parametrize(("bias", "sd_factor", "word"), [
    (0.0, 0.6, "over-confident"), (0.0, 1.8, "under-confident"), (1.0, 1.0, "")])
def test_miscalibrated_posteriors_fail(bias: float, sd_factor: float, word: str) -> None:
    y, loc, scale = _gaussian_case(bias=bias, sd_factor=sd_factor)
    res = M.run_calibration(M.gaussian_pit(y, loc, scale))
    check = M.check_calibration(res)
    assert not check.passed and word in check.message
    assert res.ks_pvalue < 1e-6


def test_nll_and_crps_prefer_the_true_posterior() -> None:
    y, loc, scale = _gaussian_case()
    good = M.mean_nll(M.gaussian_nll(y, loc, scale))
    for b, f in ((0.5, 1.0), (0.0, 0.5), (0.0, 2.0)):
        _, l2, s2 = _gaussian_case(bias=b, sd_factor=f)
        assert M.mean_nll(M.gaussian_nll(y, l2, s2)) > good + 0.02
        assert M.crps_gaussian(y, l2, s2).mean() > M.crps_gaussian(y, loc, scale).mean()
    # the paper's eq. 7 by hand, and the standardized variant of a trivial predictor is 0
    by_hand = 0.5 * np.log(2 * np.pi) + 0.5
    assert M.gaussian_nll(np.array([1.0]), 0.0, 1.0)[0] == pytest.approx(by_hand)
    assert M.standardized_nll(M.gaussian_nll(y, 0.5, 0.2), y, 0.5, 0.2) == pytest.approx(0.0)


def test_crps_from_quantiles_matches_closed_form() -> None:
    y, loc, scale = _gaussian_case(2000)
    taus = (np.arange(199) + 0.5) / 199
    q = loc[:, None] + scale[:, None] * stats.norm.ppf(taus)
    np.testing.assert_allclose(M.crps_quantiles(y, q, taus).mean(),
                               M.crps_gaussian(y, loc, scale).mean(), rtol=0.01)


def test_mae_rmse_coverage_known_values() -> None:
    y = np.array([0.0, 1.0, 2.0, 3.0])
    assert M.mae(y, y + 0.5) == 0.5 and M.rmse(y, y - 2.0) == 2.0
    assert M.coverage(np.array([0.5, 0.2, 0.95, 0.01]), 0.68) == 0.5
    with pytest.raises(ValueError):
        M.run_calibration(np.array([0.2, 1.3]))


def test_coverage_spread_is_binomial_for_independent_rows_and_wider_for_runs() -> None:
    # 4,000 calibrated rows: one row per group, the spread is the binomial sd; the same rows
    # in 40 groups whose rows share one PIT (as a run's rows share its friction), it is the
    # binomial sd of 40, ten times wider: the rows would understate it
    g = np.random.default_rng(0)
    n, k = 4000, 40
    pit = g.uniform(size=n)
    sp = M.run_coverage_spread(pit, np.arange(n))
    binom = np.sqrt(0.68 * 0.32 / n)
    assert abs(sp.sd[0.68] / binom - 1) < 0.1 and sp.groups == n
    shared = np.repeat(g.uniform(size=k), n // k)
    runs = np.repeat(np.arange(k), n // k)
    wide = M.run_coverage_spread(shared, runs)
    assert abs(wide.sd[0.68] / np.sqrt(0.68 * 0.32 / k) - 1) < 0.2
    assert wide.sd[0.68] > 5 * M.run_coverage_spread(shared, np.arange(n)).sd[0.68]
    lo, hi = wide.interval[0.95]
    assert lo <= M.coverage(shared, 0.95) <= hi
    assert M.run_coverage_spread(shared, runs) == wide  # seeded
    with pytest.raises(ValueError, match="same"):
        M.run_coverage_spread(pit, runs[:10])


def test_grid_read_outs_match_a_closed_form_gaussian() -> None:
    # a Gaussian log posterior N(m, s) on a grid wide enough: every read-out is known
    grid = torch.linspace(-1.0, 2.0, 3001, dtype=torch.float64)
    m = torch.tensor([0.3, 0.6, 0.8], dtype=torch.float64)
    s = torch.tensor([0.05, 0.1, 0.2], dtype=torch.float64)
    truth = torch.tensor([0.35, 0.4, 1.1], dtype=torch.float64)
    pts = torch.cat([grid.expand(3, -1), truth[:, None]], 1)
    logpost = -0.5 * ((pts - m[:, None]) / s[:, None]) ** 2 + 7.0  # unnormalized
    r = grid_read_outs(grid, logpost, truth)
    np.testing.assert_allclose(r["mean"], m, atol=1e-6)
    np.testing.assert_allclose(r["sd"], s, rtol=1e-4)
    np.testing.assert_allclose(r["nll"], M.gaussian_nll(truth.numpy(), m.numpy(), s.numpy()),
                               atol=1e-5)
    np.testing.assert_allclose(r["pit"], M.gaussian_pit(truth.numpy(), m.numpy(), s.numpy()),
                               atol=1e-5)


def _rows(tire, mu, n=60, seed=0):
    from rfe_pyro.physics.magic_formula import magic_formula

    g = np.random.default_rng(seed)
    x = np.stack([g.uniform(-0.05, 0.05, n), g.uniform(-0.08, 0.08, n),
                  g.uniform(3000, 7000, n)], 1)
    o = magic_formula(tire, torch.tensor(x[:, 2]), torch.tensor(x[:, 0]), torch.tensor(x[:, 1]),
                      LMUX=torch.tensor(mu), LMUY=torch.tensor(mu))
    f = np.stack([o.Fx.numpy(), o.Fy.numpy()], 1) + 100 * g.standard_normal((n, 2))
    return x, f


def test_clean_oracle_is_calibrated_on_its_own_model(tire) -> None:
    # data drawn from the oracle's own model and prior: its intervals must be nominal
    g = np.random.default_rng(1)
    mu = g.uniform(0.1, 1.0, 400)
    x, f = _rows(tire, mu, n=400)
    post = exact_posterior(tire, x, f, ("Fx", "Fy"), 100.0, 10.0, 0.1, mu_range=(0.1, 1.0),
                           noisy_inputs=False, mu_true=mu)
    assert abs(M.coverage(post.pit, 0.68) - 0.68) < 0.06
    assert abs(M.coverage(post.pit, 0.95) - 0.95) < 0.03
    # and a wrong force noise (model too sure) breaks it
    bad = exact_posterior(tire, x, f, ("Fx", "Fy"), 25.0, 10.0, 0.1, mu_range=(0.1, 1.0),
                          noisy_inputs=False, mu_true=mu)
    assert M.coverage(bad.pit, 0.68) < 0.55


def test_noisy_input_oracle_is_calibrated_on_its_own_model(tire) -> None:
    # mu from the oracle's prior, the slips and load measured through the simulator's noise
    # model: the noisy-input oracle (its flat prior on the true states the one approximation)
    # is nominal, and the clean oracle given the same measured states is far too sure
    from rfe_pyro.physics.magic_formula import magic_formula
    from rfe_pyro.simulation.dataset import NoiseModel

    g = np.random.default_rng(3)
    n = 800
    mu = g.uniform(0.1, 1.0, n)
    true_x, _ = _rows(tire, mu, n=n, seed=4)

    o = magic_formula(tire, torch.tensor(true_x[:, 2]), torch.tensor(true_x[:, 0]),
                      torch.tensor(true_x[:, 1]), LMUX=torch.tensor(mu), LMUY=torch.tensor(mu))
    true = {"kappa": true_x[:, 0], "alpha": true_x[:, 1], "Fz": true_x[:, 2],
            "Fx": o.Fx.numpy(), "Fy": o.Fy.numpy(), "Mz": o.Mz.numpy()}
    meas = NoiseModel().measure(true, g)
    x = np.stack([meas["kappa"], meas["alpha"], meas["Fz"]], 1)
    f = np.stack([meas["Fx"], meas["Fy"]], 1)
    kw = dict(observe=("Fx", "Fy"), force_std=100.0, mz_std=10.0, slip_rel_std=0.1,
              mu_range=(0.1, 1.0), mu_true=mu)
    noisy = exact_posterior(tire, x, f, noisy_inputs=True, **kw)
    # 800 rows: the coverage's sd is 1.6 points at 68 %, 0.8 at 95 %
    assert abs(M.coverage(noisy.pit, 0.68) - 0.68) < 0.05
    assert abs(M.coverage(noisy.pit, 0.95) - 0.95) < 0.025
    naive = exact_posterior(tire, x, f, noisy_inputs=False, **kw)
    assert M.coverage(naive.pit, 0.95) < 0.90  # measured 0.84-0.86 over five seeds


def test_noisy_input_oracle_is_wider_and_discrete_bayes_normalized(tire) -> None:
    mu = np.full(60, 0.5)
    x, f = _rows(tire, mu)
    kw = dict(observe=("Fx", "Fy"), force_std=100.0, mz_std=10.0, slip_rel_std=0.1,
              mu_true=mu)
    clean = exact_posterior(tire, x, f, noisy_inputs=False, **kw)
    noisy = exact_posterior(tire, x, f, noisy_inputs=True, **kw)
    assert noisy.sd.mean() > clean.sd.mean()
    d = discrete_bayes(tire, x, f, ("Fx", "Fy"), 100.0, 10.0, mu_true=mu)
    np.testing.assert_allclose(d.probs.sum(1), 1.0, atol=1e-9)
    assert np.all(np.isfinite(d.nll)) and np.all((d.pit >= 0) & (d.pit <= 1))


@pytest.mark.parametrize("noisy", [True, False], ids=["noisy", "clean"])
def test_oracle_chunking_changes_no_value(tire, noisy: bool) -> None:
    # the default chunk (rows that fit the cache) against one chunk of every row: each
    # row's posterior is its own, so the values agree (to the last bit, where vectorized
    # and scalar float kernels may differ)
    mu = np.random.default_rng(2).uniform(0.1, 1.0, 37)
    x, f = _rows(tire, mu, n=37)
    kw = dict(observe=("Fx", "Fy"), force_std=100.0, mz_std=10.0, slip_rel_std=0.1,
              noisy_inputs=noisy, mu_true=mu, grid_size=101)
    a, b = exact_posterior(tire, x, f, **kw), exact_posterior(tire, x, f, chunk=37, **kw)
    for k in ("density", "mean", "sd", "nll", "pit"):
        np.testing.assert_allclose(getattr(a, k), getattr(b, k), rtol=1e-6, atol=1e-9,
                                   err_msg=k)
