"""Check a trained amortized posterior against NUTS and the exact posterior of its own model.

``compare_to_references`` receives the model, the guide and a factory for a per-row guide
(rfe_pyro never imports concrete guides) and returns the metrics of ``rfe reference`` plus
the arrays behind them, ArviZ InferenceData of both posteriors included.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from rfe_pyro.data.tensors import TireData
from rfe_pyro.inference.svi import make_elbo
from rfe_pyro.references import diagnostics as D
from rfe_pyro.references.nuts import quadrature_posterior, run_nuts, select_rows

__all__ = ["ReferenceConfig", "compare_to_references", "optimize_per_row"]


@dataclass(frozen=True)
class ReferenceConfig:
    points: int = 200
    chains: int = 2
    warmup: int = 300
    draws: int = 500
    seed: int = 0
    vi_draws: int = 2000
    per_row_steps: int = 1500
    sbc_replicates: int = 1000
    sbc_draws: int = 99
    progress: bool = False

    def __post_init__(self) -> None:
        if min(self.points, self.chains, self.warmup, self.draws, self.vi_draws,
               self.per_row_steps, self.sbc_replicates, self.sbc_draws) < 1:
            raise ValueError("every ReferenceConfig count must be >= 1")


def optimize_per_row(model: nn.Module, guide: nn.Module, data: TireData, steps: int = 1500,
                     lr: float = 0.02, particles: int = 16, seed: int = 0) -> nn.Module:
    """Fit a non-amortized guide's own parameters on ``data`` with the model fixed."""
    import pyro

    pyro.set_rng_seed(seed)
    for p in model.parameters():
        p.requires_grad_(False)
    opt = torch.optim.Adam(guide.parameters(), lr=lr)
    elbo = make_elbo("trace", particles)
    try:
        for _ in range(steps):
            loss = elbo.differentiable_loss(model, guide, data.inputs, data.obs)
            opt.zero_grad()
            loss.backward()
            opt.step()
    finally:
        for p in model.parameters():
            p.requires_grad_(True)
    return guide


def compare_to_references(model: nn.Module, guide: nn.Module, data: TireData,
                          make_per_row_guide: Callable[[int, torch.Tensor, torch.Tensor],
                                                       nn.Module],
                          config: ReferenceConfig = ReferenceConfig()) -> tuple[dict, dict]:
    """NUTS and quadrature on ``config.points`` rows of ``data``; VI against both."""
    import arviz as az

    model.eval()
    guide.eval()
    idx = select_rows(data, min(config.points, len(data)), config.seed)
    sub = data.subset(idx)
    n = len(sub)
    nuts = run_nuts(model, sub, config.chains, config.warmup, config.draws, config.seed,
                    config.progress)
    summ = az.summary(nuts.idata, var_names=["mu"], kind="diagnostics")
    exact = quadrature_posterior(model, sub)
    nuts_flat = nuts.samples.reshape(-1, n)
    with torch.no_grad():
        t0 = time.perf_counter()
        q = guide.posterior(sub.inputs, sub.obs)
        vi_seconds = time.perf_counter() - t0
        g = torch.Generator().manual_seed(config.seed)
        u = torch.rand((config.vi_draws, n), generator=g, dtype=sub.inputs.dtype)
        q_draws = q.icdf(u.clamp(1e-6, 1 - 1e-6))
        loc, scale = q.mean.double().numpy(), q.stddev.double().numpy()
    qd = q_draws.double().numpy()
    vi_nuts = D.run_agreement(qd, nuts_flat)
    vi_exact_w1 = D.wasserstein1_samples_grid(qd, exact.grid, exact.density) / exact.sd
    nuts_w1 = D.wasserstein1_samples_grid(nuts_flat, exact.grid, exact.density) / exact.sd
    kl = D.kl_q_p_grid(loc, scale, exact.grid, exact.density.astype(np.float64))
    # gaps: the amortized guide, a per-row optimized Gaussian, log p(F) by quadrature
    opt = make_per_row_guide(n, torch.as_tensor(loc, dtype=torch.float32),
                             torch.as_tensor(scale, dtype=torch.float32))
    optimize_per_row(model, opt, sub, config.per_row_steps, seed=config.seed)
    with torch.no_grad():
        qo = opt.posterior(sub.inputs, sub.obs)
    # ELBOs by Monte Carlo (a grid cannot resolve a collapsed per-row q); log p(F) by grid
    gaps = D.GapResult(exact.log_evidence,
                       _elbo_mc(model, sub, q, config.vi_draws, config.seed),
                       _elbo_mc(model, sub, qo, config.vi_draws, config.seed))
    # PSIS of p/q on q's own draws
    with torch.no_grad():
        lj_draws = (model.likelihood_dist(q_draws, sub.inputs).log_prob(sub.obs)
                    + model.prior_dist(sub.inputs).log_prob(q_draws)).double().numpy()
        lq_draws = q.log_prob(q_draws).double().numpy()
    psis = D.run_psis(lj_draws, lq_draws, qd)
    sbc = _sbc(model, guide, data, config)
    vi_idata = az.from_dict(posterior={"mu": qd[None]})
    cdf = exact.cdf()
    inside = (np.array([np.interp(1.5, exact.grid, c) for c in cdf])
              - np.array([np.interp(0.0, exact.grid, c) for c in cdf]))
    metrics = {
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
                          "w1_over_sd_median": float(np.median(nuts_w1))},
        "vi_vs_nuts": vi_nuts.summary(),
        "vi_vs_exact": {"w1_over_sd_median": float(np.median(vi_exact_w1)),
                        "kl_mean": float(kl.mean()), "kl_median": float(np.median(kl))},
        "gap": {"amortization_mean": float(gaps.amortization.mean()),
                "approximation_mean": float(gaps.approximation.mean()),
                "log_evidence_mean": float(gaps.log_evidence.mean())},
        "psis": {"khat_share_above_0_7": psis.share_above(0.7),
                 "khat_median": float(np.median(psis.khat))},
        "sbc": {"pvalue": sbc.chi2_pvalue, "replicates": len(sbc.ranks),
                "z_mean": float(sbc.z.mean()), "z_sd": float(sbc.z.std()),
                "contraction_mean": float(sbc.contraction.mean())},
        "vi": {"seconds_per_row": vi_seconds / n},
        "checks": {"vi_vs_nuts": D.check_agreement(vi_nuts).message,
                   "psis": D.check_psis(psis).message, "sbc": D.check_sbc(sbc).message},
    }
    arrays = {"index": idx, "nuts": nuts, "exact": exact, "vi_loc": loc, "vi_scale": scale,
              "vi_idata": vi_idata, "gaps": gaps, "psis": psis, "sbc": sbc, "kl": kl,
              "inputs": sub.inputs.numpy(), "agreement": vi_nuts}
    return metrics, arrays


def _elbo_mc(model: nn.Module, data: TireData, q, draws: int, seed: int) -> np.ndarray:
    """Per-row ELBO E_q[log p(F, mu) - log q(mu)] from ``draws`` reparameterized draws."""
    g = torch.Generator().manual_seed(seed + 3)
    with torch.no_grad():
        u = torch.rand((draws, len(data)), generator=g, dtype=data.inputs.dtype)
        mu = q.icdf(u.clamp(1e-6, 1 - 1e-6))
        lj = (model.likelihood_dist(mu, data.inputs).log_prob(data.obs)
              + model.prior_dist(data.inputs).log_prob(mu))
        return (lj - q.log_prob(mu)).double().mean(0).numpy()


def _sbc(model: nn.Module, guide: nn.Module, data: TireData, config: ReferenceConfig):
    """Draw mu from the model's prior and forces from its likelihood at real tire states;
    rank the truth among the guide's draws."""
    g = torch.Generator().manual_seed(config.seed + 7)
    rows = torch.randint(len(data), (config.sbc_replicates,), generator=g)
    x = data.inputs[rows]
    with torch.no_grad():
        import pyro

        pyro.set_rng_seed(config.seed + 7)
        prior = model.prior_dist(x)
        mu = prior.sample()
        f = model.likelihood_dist(mu, x).sample()
        q = guide.posterior(x, f)
        draws = q.sample((config.sbc_draws,))
        prior_var = float(prior.variance.mean())
    return D.run_sbc(mu.double().numpy(), draws.double().numpy(), prior_var)
