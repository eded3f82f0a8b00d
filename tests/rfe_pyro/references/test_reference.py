"""NUTS reproduces quadrature; every VI-vs-reference check cuts both ways."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy import stats

from models import NormalPrior, TireModel
from models.likelihoods import GaussianLikelihood
from rfe_pyro.data.io import load_table
from rfe_pyro.nets import Normalizer
from rfe_pyro.references import diagnostics as D
from rfe_pyro.references.nuts import quadrature_posterior, run_nuts, select_rows
from tests.helpers import synthetic


class SaturatingDecoder(torch.nn.Module):
    """Fixed toy tire: F = mu Fz tanh(c slip), scale 150 N: a posterior of any width."""

    def forward(self, mu, inputs):
        loc = mu[..., None] * inputs[..., 2:3] * torch.tanh(torch.tensor([15.0, -10.0]) *
                                                            inputs[..., :2])
        return loc, torch.full_like(loc, 150.0)


def _toy():
    data = synthetic(8, seed=3)
    model = TireModel(SaturatingDecoder(), GaussianLikelihood(), NormalPrior(), Normalizer(2))
    return model, data


def test_nuts_reproduces_quadrature_posterior() -> None:
    model, data = _toy()
    nuts = run_nuts(model, data, chains=2, warmup=300, draws=1500, seed=1)
    exact = quadrature_posterior(model, data, grid_size=2001)
    s = nuts.samples.reshape(-1, len(data))
    w1 = D.wasserstein1_samples_grid(s, exact.grid, exact.density) / exact.sd
    assert np.max(w1) <= 0.05, w1
    assert nuts.divergences == 0
    summ = __import__("arviz").summary(nuts.idata, var_names=["mu"])
    assert summ["r_hat"].max() < 1.02 and summ["ess_bulk"].min() > 400


@pytest.mark.parametrize("sampler", ["batched", "pyro"])
def test_per_row_nuts_reproduces_quadrature_in_worker_processes(sampler: str) -> None:
    from rfe_pyro.references.nuts import run_nuts_per_row, run_nuts_per_row_pyro

    model, data = _toy()
    data = data.subset(np.arange(4))
    run = run_nuts_per_row if sampler == "batched" else run_nuts_per_row_pyro
    nuts = run(model, data, chains=2, warmup=200, draws=700, seed=2, workers=2)
    exact = quadrature_posterior(model, data, grid_size=2001)

    def w1_over_floor(samples: np.ndarray) -> np.ndarray:
        """Each row's W1 / sd to the exact posterior over the Monte Carlo floor that the
        chains' own effective sample size sets (about 1 for a sampler without error)."""
        w1 = D.wasserstein1_samples_grid(samples.reshape(-1, len(data)), exact.grid,
                                         exact.density) / exact.sd
        ess = __import__("arviz").ess(__import__("arviz").convert_to_dataset(samples))
        return w1 / D.w1_noise_floor(ess["x"].values)

    # measured (Pyro's): 0.60 / 0.52 / 0.94 / 1.47 (W1 0.036-0.081 sd at 433-604 effective
    # draws); a fixed 0.08 sd bound failed on the last row, at 1.5 times its noise floor
    assert nuts.samples.shape == (2, 700, 4) and nuts.divergences == 0
    assert np.max(w1_over_floor(nuts.samples)) <= 2.0
    # the check cuts both ways: the same chains a quarter sd off are far above their floor
    assert np.min(w1_over_floor(nuts.samples + 0.25 * exact.sd)) > 2.0


def test_per_row_draws_follow_the_blocks_not_the_workers(monkeypatch) -> None:
    from rfe_pyro.references import nuts as N

    model, data = _toy()
    monkeypatch.setattr(N, "ROWS_PER_BLOCK", 3)  # 8 rows: three blocks
    one = N.run_nuts_per_row(model, data, chains=3, warmup=50, draws=40, seed=1, workers=1)
    two = N.run_nuts_per_row(model, data, chains=3, warmup=50, draws=40, seed=1, workers=2)
    assert one.samples.shape == (3, 40, 8)
    assert np.array_equal(one.samples, two.samples)
    assert one.max_tree_depth >= 1
    # the chains of a row start apart, around its top mode, and inside the prior's bulk
    starts = N.chain_starts(model, data, 3)
    assert starts.shape == (8, 3) and (starts[:, 1:] > starts[:, :-1]).all()


def _posterior_pair(n=300, S=4000, bias=0.0, sd_factor=1.0, seed=0):
    rng = np.random.default_rng(seed)
    m, s = rng.uniform(0.2, 0.9, n), rng.uniform(0.02, 0.2, n)
    p = m + s * rng.standard_normal((S, n))
    q = m + bias * s + sd_factor * s * rng.standard_normal((S, n))
    return q, p, m, s


def test_agreement_passes_for_the_same_posterior() -> None:
    q, p, *_ = _posterior_pair()
    assert D.check_agreement(D.run_agreement(q, p)).passed


@pytest.mark.parametrize(("bias", "sd_factor", "word"), [
    (0.0, 1.6, "over-dispersed"), (0.0, 0.6, "under-dispersed"), (0.8, 1.0, "q above")])
def test_agreement_flags_wrong_posteriors(bias, sd_factor, word) -> None:
    q, p, *_ = _posterior_pair(bias=bias, sd_factor=sd_factor)
    check = D.check_agreement(D.run_agreement(q, p))
    assert not check.passed and word in check.message


def _logq(m, s, grid):
    return stats.norm.logpdf(grid[None], m[:, None], s[:, None])


def test_kl_and_gaps_by_quadrature() -> None:
    grid = np.linspace(-1, 2, 3001)
    m, s = np.array([0.5, 0.3]), np.array([0.1, 0.05])
    dens = stats.norm.pdf(grid[None], m[:, None], s[:, None])
    assert np.allclose(D.kl_q_p_grid(_logq(m, s, grid), grid, dens), 0, atol=1e-6)
    kl = D.kl_q_p_grid(_logq(m + 0.1, s, grid), grid, dens)  # closed form: (dm/s)^2 / 2
    np.testing.assert_allclose(kl, 0.5 * (0.1 / s) ** 2, rtol=1e-3)
    log_joint = np.log(dens) + np.log(3.0)  # evidence = 3
    g = D.run_gaps(grid, log_joint, _logq(m + 0.1, s * 1.5, grid), _logq(m, s, grid))
    np.testing.assert_allclose(g.log_evidence, np.log(3.0), atol=1e-6)
    np.testing.assert_allclose(g.approximation, 0, atol=1e-6)
    assert np.all(g.amortization > 0.05)


def test_kl_by_shape_finds_the_rows_that_carry_the_kl() -> None:
    # 20 Gaussian rows and 5 Gamma(2) rows (skewness 2 / sqrt(2) = 1.41) on one grid
    from rfe_pyro.references.oracle import GridPosterior

    grid = np.linspace(-6.0, 30.0, 40001)

    def exact(n_normal: int, n_gamma: int) -> GridPosterior:
        return GridPosterior(
            grid, np.stack([stats.norm.pdf(grid)] * n_normal
                           + [stats.gamma.pdf(grid, 2.0)] * n_gamma),
            np.r_[np.zeros(n_normal), np.full(n_gamma, 2.0)],
            np.r_[np.ones(n_normal), np.full(n_gamma, np.sqrt(2.0))], None, None)

    both = exact(20, 5)
    r = D.run_kl_by_shape(np.zeros(25), both)
    assert np.allclose(r.skewness[:20], 0.0, atol=1e-6)
    assert np.allclose(r.skewness[20:], 2 / np.sqrt(2), atol=1e-3)
    kl = np.r_[np.full(20, 0.01), np.full(5, 0.2)]  # the skewed rows carry the KL
    w = D.run_kl_by_shape(kl, both).summary(top=0.2)
    assert w["skewed_rows"] == pytest.approx(0.2) and w["top_share"] == pytest.approx(1 / 1.2)
    assert w["skewed_mean"] == pytest.approx(0.2) and w["other_mean"] == pytest.approx(0.01)
    # the other way: the KL on the symmetric rows
    w = D.run_kl_by_shape(kl[::-1], both).summary(top=0.2)
    assert w["skewed_mean"] == pytest.approx(0.01)
    assert w["other_mean"] == pytest.approx((5 * 0.2 + 15 * 0.01) / 20)
    assert np.isnan(D.run_kl_by_shape(kl[:20], exact(20, 0)).summary()["skewed_mean"])


def test_bounded_guide_read_outs_match_quadrature() -> None:
    # a truncated q near its bound: a Gaussian formula would be wrong by a lot here
    from rfe_pyro.distributions import TruncatedNormal
    from rfe_pyro.references.compare import _icdf_draws, _log_q_grid

    loc, scale = torch.tensor([0.05, 0.9]), torch.tensor([0.2, 0.3])
    q = TruncatedNormal(loc.double(), scale.double(), 0.0, 1.2)
    grid = np.linspace(1e-6, 1.2 - 1e-6, 24001)
    logq = _log_q_grid(q, grid)
    # its own density integrates to 1 on the support; KL(q || q) = 0
    np.testing.assert_allclose(np.trapezoid(np.exp(logq), grid, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(D.kl_q_p_grid(logq, grid, np.exp(logq)), 0.0, atol=1e-6)
    # against another truncated p: the quadrature KL equals a Monte Carlo KL from q's draws
    p = TruncatedNormal(torch.tensor([0.3, 0.7]).double(), scale.double(), 0.0, 1.2)
    kl = D.kl_q_p_grid(logq, grid, np.exp(_log_q_grid(p, grid)))
    x = _icdf_draws(q, 200000, 2, seed=1)
    kl_mc = (q.log_prob(x) - p.log_prob(x)).mean(0).numpy()
    np.testing.assert_allclose(kl, kl_mc, rtol=0.02)
    naive = D.kl_q_p_grid(_logq(loc.numpy(), scale.numpy(), grid), grid,
                          np.exp(_log_q_grid(p, grid)))
    assert abs(naive[0] - kl[0]) > 0.05  # the Gaussian formula misses the truncation
    # interval mass: p's mass inside q's central 95 % interval, from q's draws, equals the
    # exact value from q's icdf and p's cdf
    draws = x.numpy()
    r = D.run_agreement(draws, p.icdf(torch.rand(200000, 2).double()).numpy(),
                        levels=(0.95,))
    lo, hi = (q.icdf(torch.full((2,), t).double()) for t in (0.025, 0.975))
    exact = (p.cdf(hi) - p.cdf(lo)).numpy()
    np.testing.assert_allclose(r.interval_mass[0.95], exact, atol=0.01)


def test_psis_khat_cuts_both_ways() -> None:
    rng = np.random.default_rng(0)
    S, n = 2000, 50
    # target N(0, 1): a wider proposal is fine, a much narrower one is not
    for q_sd, ok in ((1.3, True), (0.3, False)):
        draws = q_sd * rng.standard_normal((S, n))
        r = D.run_psis(stats.norm.logpdf(draws), stats.norm.logpdf(draws, scale=q_sd), draws)
        assert D.check_psis(r).passed is ok
        if ok:
            assert np.allclose(r.is_mean, 0, atol=0.15)


@pytest.mark.parametrize(("sd_factor", "bias", "ok", "word"), [
    (1.0, 0.0, True, ""), (2.0, 0.0, False, "over-dispersed"), (0.5, 0.0, False, "under"),
    (1.0, 0.7, False, "under-dispersed or biased")])
def test_sbc_cuts_both_ways(sd_factor, bias, ok, word) -> None:
    # conjugate normal model: truth ~ N(0, 1), y ~ N(truth, 0.5^2); exact posterior known
    rng = np.random.default_rng(1)
    R, L = 2000, 99
    truth = rng.standard_normal(R)
    y = truth + 0.5 * rng.standard_normal(R)
    pm, ps = y / 1.25, np.sqrt(0.2)
    draws = pm + bias * ps + sd_factor * ps * rng.standard_normal((L, R))
    r = D.run_sbc(truth, draws, prior_var=1.0)
    check = D.check_sbc(r)
    assert check.passed is ok and word in check.message
    if ok:
        assert abs(np.mean(r.contraction) - 0.8) < 0.05


@pytest.mark.parametrize(("sd_factor", "ok", "word"), [
    (1.0, True, "within"), (0.6, False, "over-confident"), (1.6, False, "under-confident")])
def test_expected_coverage_cuts_both_ways(sd_factor, ok, word) -> None:
    rng = np.random.default_rng(2)
    R, L = 3000, 199
    truth = rng.standard_normal(R)
    y = truth + 0.5 * rng.standard_normal(R)
    draws = y / 1.25 + sd_factor * np.sqrt(0.2) * rng.standard_normal((L, R))
    r = D.run_expected_coverage(truth, draws)
    check = D.check_expected_coverage(r)
    assert check.passed is ok and word in check.message, check.message
    assert r.coverage.shape == r.levels.shape and np.all(np.diff(r.coverage) >= 0)


def test_select_rows_spans_excitation() -> None:
    data = synthetic(2000)
    idx = select_rows(data, 100)
    assert len(np.unique(idx)) == 100
    x = data.inputs.numpy()[idx]
    e = np.hypot(x[:, 0] / 0.02, x[:, 1] / 0.05)
    assert (e < 0.2).any() and (e > 2).any()
    with pytest.raises(ValueError):
        select_rows(data, 0)


REF_KEYS = ["nuts.rhat_max", "nuts.divergences", "nuts.ess_bulk_min",
            "nuts_vs_exact.w1_over_sd_max", "vi_vs_nuts.mean_diff_over_sd_median",
            "vi_vs_nuts.sd_ratio_median", "gap.amortization_mean", "gap.approximation_mean",
            "psis.khat_share_above_0_7", "sbc.pvalue", "sbc.exact_pvalue"]


def test_cli_reference_writes_metrics_netcdf_figures(small_run, small_dataset,
                                                     tmp_path) -> None:
    import json

    import arviz as az

    from rfe_pyro.cli import main
    from rfe_pyro.cli.common import figure_folder

    # a copy of the session's run: the reference is written into it, not into the run
    # that other tests (in other workers, in any order) copy
    small_run = Path(shutil.copytree(small_run, tmp_path / "runs" / small_run.name))
    page = tmp_path / "results.md"
    assert main(["reference", str(small_run), "--data", str(small_dataset), "--points", "12",
                 "--warmup", "60", "--draws", "120", "--sbc-replicates", "300",
                 "--per-row-steps", "400", "--quiet", "--results", str(page)]) == 0
    text = page.read_text()
    assert "## VI vs NUTS vs exact" in text and "over its Monte Carlo floor" in text
    # the section names the run's parent too: a study's runs share names across data folders
    folder = figure_folder(f"reference {small_run.absolute().parent.name}/{small_run.name}")
    assert f"## VI vs NUTS vs exact: run `{small_run}`" in text
    assert "--draws 120" in text and "--warmup 60" in text  # the command as it ran
    assert "--sbc-replicates 300" in text and "--per-row-steps 400" in text
    assert (tmp_path / "img" / folder / "sbc.png").is_file()
    out = small_run / "reference"
    m = json.loads((out / "metrics.json").read_text())
    for key in REF_KEYS:
        v = m
        for k in key.split("."):
            v = v[k]
        assert isinstance(v, int | float)
    assert m["gap"]["approximation_mean"] >= -1e-3  # log p(F) bounds every ELBO
    train_mu = load_table(next(small_dataset.glob("train.*")))["mu"].to_numpy()
    assert m["sbc"]["mu_range"] == [train_mu.min(), train_mu.max()]  # the labels' range
    assert "mu from the model's prior on [" in (out / "report.md").read_text()
    # the exact posterior on the guide's replicates passes SBC: the test's own null
    assert m["sbc"]["exact_pvalue"] > 0.01
    assert f"{m['sbc']['exact_pvalue']:.3g} |" in (out / "report.md").read_text()
    nuts, vi = az.from_netcdf(out / "nuts.nc"), az.from_netcdf(out / "vi.nc")
    # the batched per-row sampler's default: 16 chains per row
    assert nuts.posterior["mu"].shape[:2] == (16, 120) and vi.posterior["mu"].shape[-1] == 12
    for name in ("intervals.png", "gaps_khat.png", "sbc.png", "report.md"):
        assert (out / name).stat().st_size > 0


@pytest.mark.parametrize(("flag", "bad"), [("--sbc-range", "1,0"), ("--sbc-range", "low,high"),
                                          ("--sbc-range", "0.1"), ("--sbc-replicates", "0"),
                                          ("--sbc-replicates", "9"), ("--per-row-steps", "-3")])
def test_cli_reference_refuses_a_bad_sbc_range_or_count(small_run, small_dataset, tmp_path,
                                                        capsys, flag, bad) -> None:
    from rfe_pyro.cli import main

    out = tmp_path / "ref"
    assert main(["reference", str(small_run), "--data", str(small_dataset), "--points", "4",
                 flag, bad, "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert flag in err and len(err.strip().splitlines()) == 1 and not out.exists()


def test_too_few_sbc_replicates_or_a_seed_past_the_generators_is_refused() -> None:
    # 1 to 9 replicates had ended in an internal error (SBC by truth's five bins need two
    # each), a negative seed in numpy's (stop 57)
    from rfe_pyro.references.compare import SBC_MIN_REPLICATES, ReferenceConfig

    assert ReferenceConfig(sbc_replicates=SBC_MIN_REPLICATES).sbc_replicates == 10
    with pytest.raises(ValueError, match="sbc_replicates must be >= 10"):
        ReferenceConfig(sbc_replicates=SBC_MIN_REPLICATES - 1)
    for bad in (-1, 2**32):
        with pytest.raises(ValueError, match="seed must be in"):
            ReferenceConfig(seed=bad)


@pytest.mark.parametrize(("shift", "exact_sampler"), [(0.0, True), (0.2, False)])
def test_w1_noise_floor_tells_monte_carlo_noise_from_error(shift, exact_sampler) -> None:
    # 400 draws per row from N(shift, 1) against the exact N(0, 1) on a grid: an exact
    # sampler sits at its floor (W1 / sd about 0.064, above a 0.05 target by noise alone),
    # a 0.2 sd bias stands well above it
    rng = np.random.default_rng(0)
    grid = np.linspace(-8, 8, 4001)
    density = np.tile(stats.norm.pdf(grid), (50, 1))
    draws = rng.standard_normal((400, 50)) + shift
    ratio = D.wasserstein1_samples_grid(draws, grid, density) / D.w1_noise_floor(400)
    if exact_sampler:
        assert 0.8 < np.median(ratio) < 1.25 and (ratio > 2).mean() < 0.05
    else:
        assert np.median(ratio) > 2.5


class LinearDecoder(torch.nn.Module):
    """F = mu Fz c + N(0, 30^2): with a Normal prior the posterior of mu is Normal."""

    gain = torch.tensor([0.05, 0.03])

    def forward(self, mu, inputs):
        loc = mu[..., None] * inputs[..., 2:3] * self.gain
        return loc, torch.full_like(loc, 30.0)


class ConjugateGuide(torch.nn.Module):
    """The exact posterior of LinearDecoder's model, optionally biased (in sds), scaled, or
    wrong only where the exact mean leaves [-0.3, 1.4] (extrapolation outside training)."""

    def __init__(self, prior: NormalPrior, bias: float = 0.0, sd_factor: float = 1.0,
                 wrong_outside: bool = False) -> None:
        super().__init__()
        self.prior, self.bias, self.sd_factor = prior, bias, sd_factor
        self.wrong_outside = wrong_outside

    def posterior(self, inputs, obs, *, index=None, mu_label=None):
        a = inputs[..., 2:3] * LinearDecoder.gain
        prec = 1 / self.prior.scale**2 + (a**2).sum(-1) / 30.0**2
        mean = (self.prior.loc / self.prior.scale**2 + (a * obs).sum(-1) / 30.0**2) / prec
        sd = prec.rsqrt()
        if self.wrong_outside:
            mean = torch.where((mean < -0.3) | (mean > 1.4), mean + 3 * sd, mean)
        return torch.distributions.Normal(mean + self.bias * sd, self.sd_factor * sd)


@pytest.mark.parametrize(("guide_args", "full_ok", "range_ok"), [
    ({}, True, True),
    ({"wrong_outside": True}, False, True),  # wrong only where training had no friction
    ({"sd_factor": 0.6}, False, False), ({"bias": 0.5}, False, False)])
def test_sbc_through_the_model_on_the_training_labels_range(guide_args, full_ok,
                                                            range_ok) -> None:
    from rfe_pyro.references.compare import ReferenceConfig, run_model_sbc

    prior = NormalPrior(scale=0.6)
    model = TireModel(LinearDecoder(), GaussianLikelihood(), prior, Normalizer(2))
    data = synthetic(300, seed=4)
    guide = ConjugateGuide(prior, **guide_args)
    full = run_model_sbc(model, guide, data, ReferenceConfig())
    ranged = run_model_sbc(model, guide, data, ReferenceConfig(sbc_range=(0.1, 1.0)))
    assert D.check_sbc(full).passed is full_ok, full.chi2_pvalue
    assert D.check_sbc(ranged).passed is range_ok, ranged.chi2_pvalue


@pytest.mark.parametrize("sbc_range", [None, (0.1, 1.0)])
def test_exact_sbc_is_the_null_on_the_same_replicates(sbc_range) -> None:
    """The quadrature posterior ranked on run_model_sbc's replicates: the same truths, a
    uniform rank histogram, z-scores of mean 0 and sd 1, and ranks that agree with those of
    the analytic posterior (both are the exact one); a biased guide on the same replicates
    fails."""
    from rfe_pyro.references.compare import ReferenceConfig, run_exact_sbc, run_model_sbc

    prior = NormalPrior(scale=0.6)
    model = TireModel(LinearDecoder(), GaussianLikelihood(), prior, Normalizer(2))
    data = synthetic(300, seed=4)
    config = ReferenceConfig(sbc_range=sbc_range, sbc_replicates=2000)
    exact = run_exact_sbc(model, data, config)
    analytic = run_model_sbc(model, ConjugateGuide(prior), data, config)
    biased = run_model_sbc(model, ConjugateGuide(prior, bias=0.3), data, config)
    assert D.check_sbc(exact).passed, exact.chi2_pvalue
    assert abs(exact.z.mean()) < 0.06 and abs(exact.z.std() - 1) < 0.06
    assert abs(exact.ranks.mean() - analytic.ranks.mean()) < 1.5
    assert abs(np.median(exact.contraction) - np.median(analytic.contraction)) < 0.01
    assert not D.check_sbc(biased).passed, biased.chi2_pvalue


def test_sbc_by_truth_finds_where_over_the_prior_a_guide_departs() -> None:
    """SBC's z-scores by quintile of the truth, against the exact posterior's on the same
    replicates: the analytic posterior agrees in every bin; a guide wrong only where the
    exact mean leaves [-0.3, 1.4] departs in the outer bins alone."""
    from rfe_pyro.references.compare import ReferenceConfig, run_exact_sbc, run_model_sbc

    prior = NormalPrior(scale=0.6)
    model = TireModel(LinearDecoder(), GaussianLikelihood(), prior, Normalizer(2))
    data = synthetic(300, seed=4)
    config = ReferenceConfig(sbc_replicates=2000)
    exact = run_exact_sbc(model, data, config)
    right = run_model_sbc(model, ConjugateGuide(prior), data, config)
    outside = run_model_sbc(model, ConjugateGuide(prior, wrong_outside=True), data, config)
    np.testing.assert_array_equal(right.truth, exact.truth)
    ok = D.run_sbc_by_truth(right.truth, right.z, exact.z)
    bad = D.run_sbc_by_truth(outside.truth, outside.z, exact.z)
    assert ok.count.sum() == 2000 and len(ok.summary()) == 5
    assert np.all(np.abs(ok.z_mean - ok.ref_z_mean) < 0.1)
    assert np.all(np.abs(ok.z_sd / ok.ref_z_sd - 1) < 0.1)
    gap = np.abs(bad.z_mean - bad.ref_z_mean)
    assert gap[0] > 0.5 and gap[-1] > 0.5, gap  # the prior's tails
    assert np.all(gap[1:-1] < 0.1), gap  # the middle, where the guide is right
    with pytest.raises(ValueError, match="same replicates"):
        D.run_sbc_by_truth(right.truth, right.z[:10], exact.z)


def test_sbc_range_and_label_range_are_validated() -> None:
    from rfe_pyro.references.compare import ReferenceConfig, label_range

    assert label_range(np.array([0.3, np.nan, 0.1, 0.9])) == (0.1, 0.9)
    with pytest.raises(ValueError, match="two distinct"):
        label_range(np.array([0.5, 0.5]))
    for bad in [(1.0, 0.1), (0.1, float("inf")), (0.5,)]:
        with pytest.raises(ValueError, match="sbc_range"):
            ReferenceConfig(sbc_range=bad)
