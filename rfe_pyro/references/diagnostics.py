"""VI-versus-MCMC-versus-exact diagnostics, as pure functions on samples and grids.

Each ``run_*`` computes named per-row results; each ``check_*`` judges them and says why.
Reference posteriors are given as samples (NUTS) or as a density on a grid (quadrature);
approximate ones as location/scale (amortized Gaussian q) or samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import special, stats

from rfe_pyro.evaluation.metrics import CheckResult
from rfe_pyro.references.oracle import GridPosterior, grid_quantiles

__all__ = [
    "AgreementResult", "run_agreement", "check_agreement", "wasserstein1_samples_grid",
    "GapResult", "run_gaps", "log_evidence_grid", "PsisResult", "run_psis", "check_psis",
    "SbcResult", "run_sbc", "check_sbc", "rank_chi2_pvalue", "SbcByTruthResult",
    "SBC_TRUTH_BINS",
    "run_sbc_by_truth", "kl_q_p_grid", "kl_standard_error",
    "KlByShapeResult", "run_kl_by_shape",
    "ExpectedCoverageResult",
    "run_expected_coverage", "check_expected_coverage", "w1_noise_floor",
]


def wasserstein1_samples_grid(samples: np.ndarray, grid: np.ndarray,
                              density: np.ndarray) -> np.ndarray:
    """W1 per row between samples (S, N) and a grid density (N, G): mean |quantile gap|."""
    s = np.sort(samples, axis=0)
    taus = (np.arange(len(s)) + 0.5) / len(s)
    q = grid_quantiles(grid, density, taus)
    return np.mean(np.abs(s.T - q), axis=1)


def w1_noise_floor(ess: np.ndarray) -> np.ndarray:
    """Expected W1 / sd between ``ess`` independent draws from a Normal and the Normal itself:
    the Monte Carlo floor below which no sampler's W1 to the exact posterior can go.

    For n draws E W1 = integral of E|F_n - F| ~ sqrt(2 / (pi n)) * integral sqrt(F (1 - F)),
    about 1.28 / sqrt(n) in sd units (so 500 draws already give 0.057). A chain's effective
    sample size stands in for n. Dividing a sampler's W1 / sd by this says whether it differs
    from the exact posterior beyond its own Monte Carlo noise (ratio about 1 if it does not).
    """
    from scipy.stats import norm

    x = np.linspace(-9.0, 9.0, 20001)
    c = np.sqrt(2 / np.pi) * np.trapezoid(np.sqrt(norm.cdf(x) * norm.sf(x)), x)
    return c / np.sqrt(np.maximum(np.asarray(ess, dtype=float), 1.0))


def _q_times(logq: np.ndarray, f: np.ndarray) -> np.ndarray:
    """q * f with 0 where q is 0 (outside a bounded q's support log q = -inf)."""
    q = np.exp(logq)
    return np.where(q > 0, q * np.where(q > 0, f, 0.0), 0.0)


def kl_q_p_grid(logq: np.ndarray, grid: np.ndarray, density: np.ndarray) -> np.ndarray:
    """KL(q || p) per row by quadrature, from log q evaluated on ``grid`` by the guide's own
    distribution (any family: Normal, truncated, mixture, flow) and the exact p's density
    there; both (N, G). q's mass beyond the grid is ignored, p floored at 1e-300."""
    q_mass = np.maximum(np.trapezoid(np.exp(logq), grid, axis=1), 1e-12)
    integrand = _q_times(logq, logq - np.log(np.maximum(density, 1e-300)))
    return np.trapezoid(integrand, grid, axis=1) / q_mass


def kl_standard_error(kl: np.ndarray) -> float:
    """The standard error of the mean KL over the rows (sd / sqrt(n)): the mean of a few
    hundred rows moves by about this much with the rows drawn (measured: R7's discrete seed-1
    run 0.054 +- 0.007 on the reference rows, 0.048 +- 0.005 on 200 others), and a few rows
    with KL above a nat can carry it."""
    return float(kl.std(ddof=1) / np.sqrt(len(kl))) if len(kl) > 1 else float("nan")


@dataclass(frozen=True)
class KlByShapeResult:
    """Where the mean KL(q || p) sits over the rows: each row's KL and its exact posterior's
    skewness (the standardized third moment; a saturated tire's cliff below a long upper
    tail gives a large positive one)."""

    kl: np.ndarray
    skewness: np.ndarray

    def summary(self, top: float = 0.05, skewed: float = 1.0) -> dict[str, float]:
        """The share of the KL's sum held by the ``top`` fraction of rows, and the mean KL
        on rows with |skewness| > ``skewed`` against the rest (nan where none)."""
        k = max(1, int(round(top * len(self.kl))))
        total = float(self.kl.sum())
        sk = np.abs(self.skewness) > skewed

        def mean(m: np.ndarray) -> float:
            return float(self.kl[m].mean()) if m.any() else float("nan")

        return {"top_share": float(np.sort(self.kl)[-k:].sum() / total) if total > 0
                else float("nan"), "top": top, "skewed_threshold": skewed,
                "skewed_rows": float(sk.mean()), "skewed_mean": mean(sk),
                "other_mean": mean(~sk)}


def run_kl_by_shape(kl: np.ndarray, exact: GridPosterior) -> KlByShapeResult:
    """Each row's KL beside its exact posterior's skewness: the third central moment of
    ``exact``'s normalized density over the cube of the sd it already holds (measured on R7's
    four paper-scale runs: the 15-20 % of rows with |skewness| > 1 have 1.8-4.5 times the
    others' mean KL on three; on the fourth the same, its KL carried by one row of 1.6
    nats)."""
    g, dens = exact.grid, exact.density.astype(np.float64)
    third = np.trapezoid(dens * (g - exact.mean[:, None]) ** 3, g, axis=1)
    return KlByShapeResult(np.asarray(kl, dtype=float),
                           third / np.maximum(exact.sd, 1e-300) ** 3)


@dataclass(frozen=True)
class AgreementResult:
    """Approximation q against a reference p, per row."""

    mean_diff_over_sd: np.ndarray  # (E_q - E_p) / sd_p
    sd_ratio: np.ndarray  # sd_q / sd_p
    w1_over_sd: np.ndarray  # W1(q, p) / sd_p
    interval_mass: dict[float, np.ndarray]  # p's mass inside q's central interval

    def summary(self) -> dict[str, float]:
        return {"mean_diff_over_sd_median": float(np.median(np.abs(self.mean_diff_over_sd))),
                "sd_ratio_median": float(np.median(self.sd_ratio)),
                "w1_over_sd_median": float(np.median(self.w1_over_sd)),
                "w1_over_sd_max": float(np.max(self.w1_over_sd)),
                **{f"interval_mass_{round(100 * k)}_median": float(np.median(v))
                   for k, v in self.interval_mass.items()}}


def run_agreement(q_samples: np.ndarray, p_samples: np.ndarray,
                  levels: tuple[float, ...] = (0.68, 0.95)) -> AgreementResult:
    """Compare two sample sets (S, N) row by row (both may come from grids or NUTS)."""
    mp, sp = p_samples.mean(0), p_samples.std(0)
    mq, sq = q_samples.mean(0), q_samples.std(0)
    sp = np.maximum(sp, 1e-12)
    s_q, s_p = np.sort(q_samples, 0), np.sort(p_samples, 0)
    taus = (np.arange(200) + 0.5) / 200
    qq = np.quantile(s_q, taus, axis=0)
    qp = np.quantile(s_p, taus, axis=0)
    w1 = np.mean(np.abs(qq - qp), axis=0)
    mass = {}
    for lv in levels:
        lo, hi = np.quantile(q_samples, [(1 - lv) / 2, (1 + lv) / 2], axis=0)
        mass[lv] = np.mean((p_samples >= lo) & (p_samples <= hi), axis=0)
    return AgreementResult((mq - mp) / sp, sq / sp, w1 / sp, mass)


def check_agreement(r: AgreementResult, mean_tol: float = 0.25, sd_tol: float = 0.2,
                    mass_tol: float = 0.06) -> CheckResult:
    """Pass when, on the median row, means agree within ``mean_tol`` reference sds, sds within
    a factor 1 +- ``sd_tol``, and p's mass in q's 68 / 95 % intervals within ``mass_tol``."""
    s = r.summary()
    problems = []
    if s["mean_diff_over_sd_median"] > mean_tol:
        bias = np.median(r.mean_diff_over_sd)
        problems.append(f"means differ by {s['mean_diff_over_sd_median']:.2f} sd "
                        f"({'q above' if bias > 0 else 'q below'} the reference)")
    if abs(s["sd_ratio_median"] - 1) > sd_tol:
        problems.append(f"sd ratio {s['sd_ratio_median']:.2f} ("
                        f"{'over' if s['sd_ratio_median'] > 1 else 'under'}-dispersed)")
    for lv, m in r.interval_mass.items():
        if abs(np.median(m) - lv) > mass_tol:
            problems.append(f"{lv:.0%} interval of q holds {np.median(m):.1%} of p")
    if problems:
        return CheckResult(False, "; ".join(problems))
    return CheckResult(True, "q agrees with the reference on the median row")


@dataclass(frozen=True)
class GapResult:
    """Per row, nats: log p(F) by quadrature, ELBO of the amortized and of the per-row
    optimized guide; gaps as in Cremer et al. (2018)."""

    log_evidence: np.ndarray
    elbo_amortized: np.ndarray
    elbo_optimal: np.ndarray

    @property
    def approximation(self) -> np.ndarray:
        return self.log_evidence - self.elbo_optimal

    @property
    def amortization(self) -> np.ndarray:
        return self.elbo_optimal - self.elbo_amortized


def _elbo_grid(logq: np.ndarray, grid: np.ndarray, log_joint: np.ndarray) -> np.ndarray:
    return np.trapezoid(_q_times(logq, log_joint - logq), grid, axis=1)


def log_evidence_grid(grid: np.ndarray, log_joint: np.ndarray) -> np.ndarray:
    """log int p(F, mu) d mu per row by the trapezoid rule; ``log_joint`` is (N, G)."""
    m = log_joint.max(1, keepdims=True)
    return np.log(np.trapezoid(np.exp(log_joint - m), grid, axis=1)) + m[:, 0]


def run_gaps(grid: np.ndarray, log_joint: np.ndarray, amortized_logq: np.ndarray,
             optimal_logq: np.ndarray) -> GapResult:
    """ELBOs by quadrature of two guides (log q on ``grid``, (N, G), from their own
    distributions) against the log evidence. Exact when the grid resolves every q; for sharp
    guides pass Monte Carlo ELBOs to :class:`GapResult` directly (as ``rfe reference``
    does)."""
    return GapResult(log_evidence_grid(grid, log_joint),
                     _elbo_grid(amortized_logq, grid, log_joint),
                     _elbo_grid(optimal_logq, grid, log_joint))


@dataclass(frozen=True)
class PsisResult:
    khat: np.ndarray  # Pareto k-hat of p/q per row
    is_mean: np.ndarray  # importance-reweighted posterior mean
    is_sd: np.ndarray

    def share_above(self, k: float = 0.7) -> float:
        return float(np.mean(self.khat > k))


def run_psis(log_joint_at: np.ndarray, log_q_at: np.ndarray, draws: np.ndarray) -> PsisResult:
    """PSIS on weights p(F, mu)/q(mu) of ``draws`` (S, N) from q: k-hat per row and what
    importance reweighting recovers."""
    import arviz as az

    lw = log_joint_at - log_q_at  # (S, N)
    lw_s, k = az.psislw(lw.T.copy())
    w = np.exp(lw_s - special.logsumexp(lw_s, axis=1, keepdims=True))
    mean = (w * draws.T).sum(1)
    sd = np.sqrt(np.maximum((w * draws.T**2).sum(1) - mean**2, 0))
    return PsisResult(np.asarray(k), mean, sd)


def check_psis(r: PsisResult, k: float = 0.7, max_share: float = 0.1) -> CheckResult:
    share = r.share_above(k)
    if share > max_share:
        return CheckResult(False, f"{share:.0%} of rows have k-hat > {k}: q misses mass "
                           "there; do not trust those rows")
    return CheckResult(True, f"{share:.0%} of rows have k-hat > {k}")


@dataclass(frozen=True)
class ExpectedCoverageResult:
    """Expected coverage (Hermans et al. 2022; TARP in one dimension): the share of
    replicates whose truth lies inside q's central interval at each credibility level."""

    levels: np.ndarray
    coverage: np.ndarray
    max_abs_error: float


def run_expected_coverage(truth: np.ndarray, posterior_draws: np.ndarray,
                          levels: np.ndarray | None = None) -> ExpectedCoverageResult:
    """``truth`` (R,) from the prior, ``posterior_draws`` (L, R) given the data simulated
    from each: the truth's level is that of the smallest central interval holding it."""
    levels = np.linspace(0.05, 0.95, 19) if levels is None else np.asarray(levels)
    u = (posterior_draws < truth[None, :]).mean(0) + 0.5 / posterior_draws.shape[0]
    level_of_truth = np.abs(2 * u - 1)
    cov = np.array([np.mean(level_of_truth <= a) for a in levels])
    return ExpectedCoverageResult(levels, cov, float(np.max(np.abs(cov - levels))))


def check_expected_coverage(r: ExpectedCoverageResult, tolerance: float = 0.05,
                            ) -> CheckResult:
    """Pass when every level's expected coverage is within ``tolerance`` of nominal."""
    if r.max_abs_error > tolerance:
        worst = int(np.argmax(np.abs(r.coverage - r.levels)))
        side = "over-confident" if r.coverage[worst] < r.levels[worst] else "under-confident"
        return CheckResult(False, f"expected coverage {r.coverage[worst]:.0%} at level "
                           f"{r.levels[worst]:.0%}: {side}")
    return CheckResult(True, f"expected coverage within {r.max_abs_error:.1%} of nominal")


@dataclass(frozen=True)
class SbcResult:
    ranks: np.ndarray  # rank of the true draw among L posterior draws, per replicate
    num_draws: int
    chi2_pvalue: float
    z: np.ndarray  # (posterior mean - truth) / posterior sd
    contraction: np.ndarray  # 1 - posterior var / prior var
    expected: ExpectedCoverageResult | None = None
    truth: np.ndarray | None = None  # the truths ranked, per replicate


def rank_chi2_pvalue(ranks: np.ndarray, num_draws: int, bins: int = 20) -> float:
    """The chi-square test of uniform ranks in 0..``num_draws`` on ``bins`` equal bins (of
    equal width in ranks when ``bins`` divides num_draws + 1, as for SBC's 99 draws)."""
    counts = np.histogram(ranks, bins=bins, range=(0, num_draws + 1))[0]
    return float(stats.chisquare(counts).pvalue)


def run_sbc(truth: np.ndarray, posterior_draws: np.ndarray, prior_var: float,
            bins: int = 20) -> SbcResult:
    """Simulation-based calibration (Talts et al. 2018): ``truth`` (R,) drawn from the prior,
    data from the model, ``posterior_draws`` (L, R) from the posterior given those data."""
    L = posterior_draws.shape[0]
    ranks = np.sum(posterior_draws < truth[None, :], axis=0)
    m, s = posterior_draws.mean(0), posterior_draws.std(0)
    return SbcResult(ranks, L, rank_chi2_pvalue(ranks, L, bins),
                     (m - truth) / np.maximum(s, 1e-12),
                     1 - s**2 / prior_var, run_expected_coverage(truth, posterior_draws),
                     np.asarray(truth, dtype=float))


@dataclass(frozen=True)
class SbcByTruthResult:
    """Two posteriors' SBC z-scores on the same replicates, by quantile bin of the truth
    drawn: where over the prior one departs from the other (a guide from its model's exact
    posterior). ``edges`` (bins + 1,) of the truth; per bin the z-scores' mean and sd."""

    edges: np.ndarray
    count: np.ndarray
    z_mean: np.ndarray
    z_sd: np.ndarray
    ref_z_mean: np.ndarray
    ref_z_sd: np.ndarray

    def summary(self) -> list[dict]:
        return [{"truth": [float(a), float(b)], "replicates": int(n), "z_mean": float(m),
                 "z_sd": float(sd), "ref_z_mean": float(rm), "ref_z_sd": float(rsd)}
                for a, b, n, m, sd, rm, rsd in zip(
                    self.edges[:-1], self.edges[1:], self.count, self.z_mean, self.z_sd,
                    self.ref_z_mean, self.ref_z_sd, strict=True)]


#: quantile bins of the truth in :func:`run_sbc_by_truth` (two replicates each at least)
SBC_TRUTH_BINS = 5


def run_sbc_by_truth(truth: np.ndarray, z: np.ndarray, ref_z: np.ndarray,
                     bins: int = SBC_TRUTH_BINS,
                     ) -> SbcByTruthResult:
    """The z-scores ``z`` of one posterior and ``ref_z`` of a reference (the exact
    posterior) on the same replicates, by ``bins`` quantile bins of their ``truth``. Even an
    exact posterior's z has a mean by bin (it shrinks towards the prior), so a posterior is
    read against the reference's bins, not against 0 and 1."""
    truth, z, ref_z = (np.asarray(a, dtype=float) for a in (truth, z, ref_z))
    if not truth.shape == z.shape == ref_z.shape or truth.ndim != 1:
        raise ValueError("truth, z and ref_z must be 1-D arrays of one length (the same "
                         "replicates)")
    if bins < 1 or len(truth) < 2 * bins:
        raise ValueError("bins must be >= 1, with at least two replicates per bin")
    edges = np.quantile(truth, np.linspace(0, 1, bins + 1))
    idx = np.clip(np.searchsorted(edges, truth, side="right") - 1, 0, bins - 1)
    parts = [(z[idx == k], ref_z[idx == k]) for k in range(bins)]
    return SbcByTruthResult(edges, np.array([len(a) for a, _ in parts]),
                            np.array([a.mean() for a, _ in parts]),
                            np.array([a.std() for a, _ in parts]),
                            np.array([b.mean() for _, b in parts]),
                            np.array([b.std() for _, b in parts]))


def check_sbc(r: SbcResult, alpha: float = 0.01) -> CheckResult:
    if r.chi2_pvalue < alpha:
        mid = np.mean(np.abs(r.ranks / r.num_draws - 0.5) < 0.25)
        shape = ("over-dispersed (ranks pile in the middle)" if mid > 0.55 else
                 "under-dispersed or biased (ranks pile at the edges or one side)")
        return CheckResult(False, f"rank histogram not uniform (chi2 p = {r.chi2_pvalue:.2g}):"
                           f" {shape}")
    return CheckResult(True, f"rank histogram uniform (chi2 p = {r.chi2_pvalue:.2g})")
