"""Check a trained amortized posterior against NUTS and the exact posterior of its own model.

``compare_to_references`` receives the model, the guide and a factory for a per-row guide
(rfe_pyro never imports concrete guides) and returns the metrics of ``rfe reference`` plus
the arrays behind them, ArviZ InferenceData of both posteriors included.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from rfe_pyro.data.tensors import TireData
from rfe_pyro.fields import check_kinds
from rfe_pyro.inference.losses import make_elbo
from rfe_pyro.nets import frozen
from rfe_pyro.references import diagnostics as D
from rfe_pyro.references.nuts import (
    NUTS_DEFAULTS,
    NutsResult,
    quadrature_posterior,
    run_nuts,
    run_nuts_per_row,
    run_nuts_per_row_pyro,
    select_rows,
)
from rfe_pyro.references.oracle import GridPosterior

__all__ = ["ReferenceConfig", "ReferenceComparison", "compare_to_references",
           "label_range", "NUTS_DEFAULTS", "NUTS_KINDS", "optimize_per_row",
           "run_exact_check", "run_exact_sbc", "run_model_sbc", "sbc_replicates",
           "SBC_MIN_REPLICATES"]


#: the fewest SBC replicates a reference takes: two per bin of SBC by truth
SBC_MIN_REPLICATES = 2 * D.SBC_TRUTH_BINS

#: the NUTS runs :class:`ReferenceConfig` knows (their defaults: ``NUTS_DEFAULTS``)
NUTS_KINDS = tuple(NUTS_DEFAULTS)


@dataclass(frozen=True)
class ReferenceConfig:
    points: int = 200
    chains: int | None = None  # None: the NUTS kind's default (NUTS_DEFAULTS)
    warmup: int = 300
    draws: int | None = None  # None: the NUTS kind's default (NUTS_DEFAULTS)
    seed: int = 0
    vi_draws: int = 2000
    per_row_steps: int = 1500
    sbc_replicates: int = 1000
    sbc_draws: int = 99
    progress: bool = False
    #: "per-row": NUTS on each row's 1-D posterior with its own adaptation, the chains of a
    #: block of rows side by side, blocks spread over ``workers`` processes;
    #: "per-row-pyro": the same posteriors under Pyro's NUTS, one row and chain at a time
    #: (its cross-check, 30 times slower per row); "joint": Pyro's NUTS, one chain over all
    #: rows (one step size)
    nuts: str = "per-row"
    workers: int = 2
    #: SBC draws mu from the model's prior restricted to this range (the training labels',
    #: :func:`label_range`) and ranks it among q's draws restricted alike; None: the whole
    #: prior, whose tails reach friction the model never saw in training
    sbc_range: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        check_kinds(self)  # a value of another kind is named before it is compared
        if self.nuts not in NUTS_KINDS or self.workers < 1:
            raise ValueError(f"nuts must be one of {NUTS_KINDS}, and workers >= 1")
        chains, draws = NUTS_DEFAULTS[self.nuts]
        if self.chains is None:
            object.__setattr__(self, "chains", chains)
        if self.draws is None:
            object.__setattr__(self, "draws", draws)
        if min(self.points, self.chains, self.warmup, self.draws, self.vi_draws,
               self.per_row_steps, self.sbc_replicates, self.sbc_draws) < 1:
            raise ValueError("every ReferenceConfig count must be >= 1")
        if self.sbc_replicates < SBC_MIN_REPLICATES:  # SBC by truth needs two per bin
            raise ValueError(f"sbc_replicates must be >= {SBC_MIN_REPLICATES} (two per bin of "
                             f"SBC by truth's {D.SBC_TRUTH_BINS}), got {self.sbc_replicates}")
        if not 0 <= self.seed < 2**32:
            raise ValueError(f"seed must be in 0 .. 2**32 - 1, got {self.seed}")
        if self.sbc_range is not None and not (
                len(self.sbc_range) == 2 and all(map(math.isfinite, self.sbc_range))
                and self.sbc_range[0] < self.sbc_range[1]):
            raise ValueError(f"sbc_range must be (low, high) with low < high, got "
                             f"{self.sbc_range!r}")


def optimize_per_row(model: nn.Module, guide: nn.Module, data: TireData, steps: int = 1500,
                     lr: float = 0.02, particles: int = 16, seed: int = 0) -> nn.Module:
    """Fit a non-amortized guide's own parameters on ``data`` with the model fixed."""
    import pyro

    pyro.set_rng_seed(seed)
    opt = torch.optim.Adam(guide.parameters(), lr=lr)
    elbo = make_elbo("trace", particles)
    with frozen(model):
        for _ in range(steps):
            loss = elbo.differentiable_loss(model, guide, data.inputs, data.obs)
            opt.zero_grad()
            loss.backward()
            opt.step()
    return guide


@dataclass
class ReferenceComparison:
    """What :func:`compare_to_references` returns: the metrics (as in metrics.json) and the
    per-row arrays behind them."""

    metrics: dict
    index: np.ndarray  # rows of the data compared
    inputs: np.ndarray
    nuts: NutsResult
    exact: GridPosterior
    vi_draws: np.ndarray  # (S, N) draws of q by its icdf
    vi_lo: np.ndarray  # q's 2.5 % and 97.5 % quantiles
    vi_hi: np.ndarray
    vi_idata: object  # ArviZ InferenceData of the VI draws
    agreement: D.AgreementResult
    kl: np.ndarray
    gaps: D.GapResult
    psis: D.PsisResult
    sbc: D.SbcResult
    #: the model's exact posterior ranked on the same replicates: SBC's own null, which tells
    #: a low p of the guide's from one of the test's
    exact_sbc: D.SbcResult


def compare_to_references(model: nn.Module, guide: nn.Module, data: TireData,
                          make_per_row_guide: Callable[[int, torch.Tensor, torch.Tensor],
                                                       nn.Module],
                          config: ReferenceConfig = ReferenceConfig()) -> ReferenceComparison:
    """NUTS and quadrature on ``config.points`` rows of ``data``; VI against both. Every
    read-out of q (draws, quantiles, KL, ELBO, PSIS) uses the guide's distribution itself."""
    import arviz as az

    model.eval()
    guide.eval()
    idx = select_rows(data, min(config.points, len(data)), config.seed)
    sub = data.subset(idx)
    if config.nuts in ("per-row", "per-row-pyro"):
        run = run_nuts_per_row if config.nuts == "per-row" else run_nuts_per_row_pyro
        nuts = run(model, sub, config.chains, config.warmup, config.draws, config.seed,
                   config.workers, config.progress)
    else:
        nuts = run_nuts(model, sub, config.chains, config.warmup, config.draws, config.seed,
                        config.progress)
    exact = quadrature_posterior(model, sub)
    q, vi_seconds = _timed_posterior(guide, sub)
    draws = _icdf_draws(q, config.vi_draws, len(sub), config.seed)
    qd = draws.double().numpy()
    nuts_flat = nuts.samples.reshape(-1, len(sub))
    agreement = D.run_agreement(qd, nuts_flat)
    kl = D.kl_q_p_grid(_log_q_grid(q, exact.grid), exact.grid, exact.density.astype(np.float64))
    gaps = _gaps(model, guide, sub, q, exact, make_per_row_guide, config)
    with torch.no_grad():
        psis = D.run_psis(model.log_joint(draws, sub.inputs, sub.obs).double().numpy(),
                          q.log_prob(draws).double().numpy(), qd)
        lo, hi = (q.icdf(torch.full((len(sub),), t, dtype=sub.inputs.dtype)).double().numpy()
                  for t in (0.025, 0.975))
    sbc = run_model_sbc(model, guide, data, config)
    res = ReferenceComparison({}, idx, sub.inputs.numpy(), nuts, exact, qd, lo, hi,
                              az.from_dict(posterior={"mu": qd[None]}), agreement, kl, gaps,
                              psis, sbc, run_exact_sbc(model, data, config))
    res.metrics = _metrics(res, nuts_flat, vi_seconds, config.sbc_range)
    return res


def _timed_posterior(guide: nn.Module, data: TireData):
    with torch.no_grad():
        t0 = time.perf_counter()
        q = guide.posterior(data.inputs, data.obs)
        return q, time.perf_counter() - t0


def _icdf_draws(q, draws: int, n: int, seed: int,
                mu_range: tuple[float, float] | None = None) -> torch.Tensor:
    """(draws, n) reparameterized draws of q through its own icdf (any family); restricted
    to ``mu_range`` when given (uniforms between q's cdf at its ends)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        u = torch.rand((draws, n), generator=g).to(q.mean.dtype)
        if mu_range is None:
            return q.icdf(u.clamp(1e-6, 1 - 1e-6))
        a, b = (q.cdf(torch.full((n,), v, dtype=q.mean.dtype)) for v in mu_range)
        return q.icdf((a + (b - a) * u).clamp(1e-6, 1 - 1e-6)).clamp(*mu_range)


def _log_q_grid(q, grid: np.ndarray) -> np.ndarray:
    """(N, G) log q on ``grid`` from the distribution itself (-inf outside its support)."""
    g = torch.as_tensor(grid, dtype=q.mean.dtype)[:, None].expand(-1, q.batch_shape[0])
    lo, hi = _support(q)
    inside = (g >= lo) & (g <= hi)
    with torch.no_grad():
        lq = q.log_prob(torch.minimum(torch.maximum(g, lo), hi))
    return torch.where(inside, lq, torch.full_like(lq, -math.inf)).T.double().numpy()


def _support(q) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-row lower and upper bounds of q's support (infinite when unbounded)."""
    sup, shape, dt = q.support, q.batch_shape, q.mean.dtype
    bounds = [torch.as_tensor(getattr(sup, k, v), dtype=dt).expand(shape)
              for k, v in (("lower_bound", -math.inf), ("upper_bound", math.inf))]
    return bounds[0], bounds[1]


def _gaps(model, guide, sub: TireData, q, exact: GridPosterior, make_per_row_guide,
          config: ReferenceConfig) -> D.GapResult:
    """Amortization and approximation gaps (Cremer et al. 2018): the amortized guide, a
    per-row optimized Gaussian started at q's mean and sd, and log p(F) by quadrature. The
    ELBOs are Monte Carlo (a grid cannot resolve a collapsed per-row q)."""
    opt = make_per_row_guide(len(sub), q.mean.detach().float(), q.stddev.detach().float())
    optimize_per_row(model, opt, sub, config.per_row_steps, seed=config.seed)
    with torch.no_grad():
        qo = opt.posterior(sub.inputs, sub.obs)
    return D.GapResult(exact.log_evidence,
                       _elbo_mc(model, sub, q, config.vi_draws, config.seed),
                       _elbo_mc(model, sub, qo, config.vi_draws, config.seed))


def _metrics(r: ReferenceComparison, nuts_flat: np.ndarray, vi_seconds: float,
             cfg_range: tuple[float, float] | None) -> dict:
    import arviz as az

    n = len(r.index)
    summ = az.summary(r.nuts.idata, var_names=["mu"], kind="diagnostics")
    vi_exact_w1 = D.wasserstein1_samples_grid(r.vi_draws, r.exact.grid, r.exact.density)
    nuts_w1 = D.wasserstein1_samples_grid(nuts_flat, r.exact.grid, r.exact.density)
    vi_exact_w1, nuts_w1 = vi_exact_w1 / r.exact.sd, nuts_w1 / r.exact.sd
    # W1 of a finite chain is never 0: compare it with the floor its own ESS sets
    over_floor = nuts_w1 / D.w1_noise_floor(summ["ess_bulk"].to_numpy())
    cdf = r.exact.cdf()
    inside = (np.array([np.interp(1.5, r.exact.grid, c) for c in cdf])
              - np.array([np.interp(0.0, r.exact.grid, c) for c in cdf]))
    nuts = r.nuts
    return {
        "points": n,
        "exact": {"mass_outside_0_1p5_mean": float(np.mean(1 - inside)),
                  "rows_with_mass_outside_0_1p5_above_1pct": float(np.mean(1 - inside > 0.01))},
        "nuts": {"rhat_max": float(summ["r_hat"].max()),
                 "rhat_share_above_1_01": float((summ["r_hat"] > 1.01).mean()),
                 "ess_bulk_min": float(summ["ess_bulk"].min()),
                 "ess_tail_min": float(summ["ess_tail"].min()),
                 "divergences": int(nuts.divergences), "step_sizes": nuts.step_sizes,
                 "seconds": nuts.seconds, "seconds_per_row": nuts.seconds / n},
        "nuts_vs_exact": {"w1_over_sd_max": float(nuts_w1.max()),
                          "w1_over_sd_share_above_0_05": float((nuts_w1 > 0.05).mean()),
                          "w1_over_sd_median": float(np.median(nuts_w1)),
                          "w1_over_noise_floor_median": float(np.median(over_floor)),
                          "w1_over_noise_floor_max": float(over_floor.max()),
                          "share_above_2x_noise_floor": float((over_floor > 2).mean())},
        "vi_vs_nuts": r.agreement.summary(),
        "vi_vs_exact": {"w1_over_sd_median": float(np.median(vi_exact_w1)),
                        "kl_mean": float(r.kl.mean()), "kl_se": D.kl_standard_error(r.kl),
                        "kl_median": float(np.median(r.kl)),
                        "kl_by_shape": D.run_kl_by_shape(r.kl, r.exact).summary()},
        "gap": {"amortization_mean": float(r.gaps.amortization.mean()),
                "approximation_mean": float(r.gaps.approximation.mean()),
                "log_evidence_mean": float(r.gaps.log_evidence.mean())},
        "psis": {"khat_share_above_0_7": r.psis.share_above(0.7),
                 "khat_median": float(np.median(r.psis.khat))},
        "sbc": {"pvalue": r.sbc.chi2_pvalue, "replicates": len(r.sbc.ranks),
                "mu_range": None if cfg_range is None else list(cfg_range),
                "z_mean": float(r.sbc.z.mean()), "z_sd": float(r.sbc.z.std()),
                "contraction_mean": float(r.sbc.contraction.mean()),
                "expected_coverage_max_error": r.sbc.expected.max_abs_error,
                "exact_pvalue": r.exact_sbc.chi2_pvalue,
                "exact_z_sd": float(r.exact_sbc.z.std()),
                # where over the prior q departs from the exact posterior (same replicates)
                "by_truth": D.run_sbc_by_truth(r.sbc.truth, r.sbc.z, r.exact_sbc.z).summary()},
        "vi": {"seconds_per_row": vi_seconds / n},
        "checks": {"vi_vs_nuts": D.check_agreement(r.agreement).message,
                   "psis": D.check_psis(r.psis).message, "sbc": D.check_sbc(r.sbc).message,
                   "expected_coverage": D.check_expected_coverage(r.sbc.expected).message},
    }


def _elbo_mc(model: nn.Module, data: TireData, q, draws: int, seed: int) -> np.ndarray:
    """Per-row ELBO E_q[log p(F, mu) - log q(mu)] from ``draws`` reparameterized draws."""
    mu = _icdf_draws(q, draws, len(data), seed + 3)
    with torch.no_grad():
        return (model.log_joint(mu, data.inputs, data.obs) - q.log_prob(mu)).double().mean(
            0).numpy()


def label_range(mu: np.ndarray) -> tuple[float, float]:
    """The range of the friction labels a model was trained on (finite values only)."""
    mu = np.asarray(mu, dtype=float)
    mu = mu[np.isfinite(mu)]
    if mu.size == 0 or mu.min() == mu.max():
        raise ValueError("the training labels need at least two distinct finite values")
    return float(mu.min()), float(mu.max())


def _restricted_prior_draws(prior, mu_range: tuple[float, float], tries: int = 200,
                            ) -> torch.Tensor:
    """One draw per row of ``prior`` given that it falls in ``mu_range``, by rejection (any
    prior family; no cdf needed)."""
    lo, hi = mu_range
    out = torch.full(prior.batch_shape, float("nan"))
    todo = torch.ones(prior.batch_shape, dtype=torch.bool)
    for _ in range(tries):
        mu = prior.sample()
        take = todo & (mu >= lo) & (mu <= hi)
        out[take] = mu[take]
        todo &= ~take
        if not todo.any():
            return out
    raise ValueError(f"SBC: the model's prior puts almost no mass on mu in [{lo:g}, {hi:g}] "
                     f"for {int(todo.sum())} rows (no draw in {tries} tries)")


def sbc_replicates(model: nn.Module, data: TireData,
                   config: ReferenceConfig = ReferenceConfig()) -> TireData:
    """The replicates that SBC ranks: ``config.sbc_replicates`` real tire states drawn from
    ``data``, mu from the model's prior there (restricted to ``config.sbc_range`` when
    given), forces from its likelihood; ``mu`` of the result is the truth. Leaves the global
    RNG where :func:`run_model_sbc` continues from it."""
    import pyro

    g = torch.Generator().manual_seed(config.seed + 7)
    rows = torch.randint(len(data), (config.sbc_replicates,), generator=g)
    x = data.inputs[rows]
    with torch.no_grad():
        pyro.set_rng_seed(config.seed + 7)
        prior = model.prior_dist(x)
        if config.sbc_range is None:
            mu = prior.sample()
        else:
            mu = _restricted_prior_draws(prior, config.sbc_range)
        f = model.likelihood_dist(mu, x).sample()
    return TireData(x, f, mu, torch.full_like(mu, -1, dtype=torch.long), data.observe)


def _sbc_prior_var(model: nn.Module, reps: TireData, config: ReferenceConfig) -> float:
    """The prior variance SBC's contraction divides by: the model's (mean over the
    replicates' states) or, restricted, that of the truths drawn."""
    if config.sbc_range is not None:
        return float(reps.mu.var())
    with torch.no_grad():
        return float(model.prior_dist(reps.inputs).variance.mean())


def run_model_sbc(model: nn.Module, guide: nn.Module, data: TireData,
                  config: ReferenceConfig = ReferenceConfig()) -> D.SbcResult:
    """Simulation-based calibration through the learned model: mu from its prior (restricted
    to ``config.sbc_range`` when given) at real tire states, forces from its likelihood, the
    truth ranked among the guide's draws (restricted alike: if q is the posterior under the
    whole prior, q restricted is the posterior under the restricted one)."""
    reps = sbc_replicates(model, data, config)
    with torch.no_grad():
        q = guide.posterior(reps.inputs, reps.obs)
        if config.sbc_range is None:
            draws = q.sample((config.sbc_draws,))
        else:
            draws = _icdf_draws(q, config.sbc_draws, len(reps), config.seed + 8,
                                config.sbc_range)
    return D.run_sbc(reps.mu.double().numpy(), draws.double().numpy(),
                     _sbc_prior_var(model, reps, config))


def run_exact_sbc(model: nn.Module, data: TireData,
                  config: ReferenceConfig = ReferenceConfig()) -> D.SbcResult:
    """SBC of the model's exact posterior (quadrature) on :func:`run_model_sbc`'s replicates
    (the same states, truths and forces), drawn through its grid cdf and restricted alike:
    the test's own null. Its p-values are uniform when the test is right at these sizes, so
    their share below a level measures how often SBC rejects a posterior that is exact."""
    reps = sbc_replicates(model, data, config)
    exact = quadrature_posterior(model, reps)
    cdf = exact.cdf()
    u = np.random.default_rng(config.seed + 8).random((config.sbc_draws, len(reps)))
    if config.sbc_range is not None:
        a, b = (np.array([np.interp(v, exact.grid, c) for c in cdf]) for v in config.sbc_range)
        u = a + (b - a) * u
    draws = _grid_draws(exact.grid, cdf, u)
    if config.sbc_range is not None:
        draws = draws.clip(*config.sbc_range)
    return D.run_sbc(reps.mu.double().numpy(), draws, _sbc_prior_var(model, reps, config))


def _grid_draws(grid: np.ndarray, cdf: np.ndarray, u: np.ndarray) -> np.ndarray:
    """(S, N) draws of grid posteriors by their cdfs (N, G) at uniforms ``u`` (S, N)."""
    return np.stack([np.interp(u[:, i], c, grid) for i, c in enumerate(cdf)], 1)


def run_exact_check(model: nn.Module, guide: nn.Module, data: TireData,
                    config: ReferenceConfig = ReferenceConfig()) -> dict:
    """VI against its own model's exact posterior (quadrature, no NUTS) on ``config.points``
    rows: mean KL(q || p), median |mean difference| in exact sds, median sd ratio, the share
    of rows with PSIS k-hat > 0.7 and the SBC p-value. A cheap companion of
    :func:`compare_to_references` for studies over many runs."""
    model.eval()
    guide.eval()
    idx = select_rows(data, min(config.points, len(data)), config.seed)
    sub = data.subset(idx)
    exact = quadrature_posterior(model, sub)
    with torch.no_grad():
        q = guide.posterior(sub.inputs, sub.obs)
    draws = _icdf_draws(q, config.vi_draws, len(sub), config.seed)
    g = np.random.default_rng(config.seed)
    u = g.random((config.vi_draws, len(sub)))
    exact_draws = _grid_draws(exact.grid, exact.cdf(), u)
    agreement = D.run_agreement(draws.double().numpy(), exact_draws)
    kl = D.kl_q_p_grid(_log_q_grid(q, exact.grid), exact.grid, exact.density.astype(np.float64))
    with torch.no_grad():
        psis = D.run_psis(model.log_joint(draws, sub.inputs, sub.obs).double().numpy(),
                          q.log_prob(draws).double().numpy(), draws.double().numpy())
    sbc = run_model_sbc(model, guide, data, config)
    s = agreement.summary()
    return {"points": len(sub), "kl_mean": float(kl.mean()), "kl_se": D.kl_standard_error(kl),
            "mean_diff_over_sd_median": s["mean_diff_over_sd_median"],
            "sd_ratio_median": s["sd_ratio_median"],
            "khat_share_above_0_7": psis.share_above(0.7), "sbc_pvalue": sbc.chi2_pvalue,
            "sbc_range": None if config.sbc_range is None else list(config.sbc_range),
            "expected_coverage_max_error": sbc.expected.max_abs_error}
