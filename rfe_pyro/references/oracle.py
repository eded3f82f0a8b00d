"""Reference posteriors of friction under the simulator's true tire and noise model.

The simulator knows everything, so p(mu | measurements) is computable by 1-D quadrature on a
fine friction grid, with a uniform prior on ``mu_range``:

* **clean oracle**: given the noise-free tire states (perfect slip and load sensors), the only
  noise is on the forces: F_meas ~ N(MF(mu, kappa, alpha, Fz), sigma_F^2) per component.
* **noisy-input oracle** (the fair target: it sees what the estimator sees): the true states
  are integrated out given the measured ones. Approximation: a flat prior on the true
  states, so p(kappa | kappa_meas) is proportional to the multiplicative-noise likelihood
  N(kappa_meas; kappa, (r kappa)^2) (likewise alpha), and p(Fz | Fz_meas) = N(Fz_meas,
  sigma_F^2); each is integrated by Gauss-Hermite quadrature with ``nodes`` points.
* **discrete Bayes** (paper eq. 2): J friction hypotheses, force noise only, measured states.
  Its posterior is a probability per hypothesis, not a density; for log scores its mass is
  spread evenly over each hypothesis' bin (width = the spacing of the hypotheses).

With the data's own prior (``rfe simulate --mu continuous``, range [0.1, 1]) no estimator
can beat the noisy-input oracle's expected log loss; with the paper's 10 discrete levels the
uniform prior on [0.05, 1.05] makes it a reference, not a strict bound.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache

import numpy as np
import torch
from numpy.polynomial.hermite_e import hermegauss
from tqdm.auto import tqdm

from rfe_pyro.data.tensors import rows_per_chunk
from rfe_pyro.physics.magic_formula import magic_formula
from rfe_pyro.physics.tir import TireParams

__all__ = ["GridPosterior", "exact_posterior", "discrete_bayes", "oracle_prior_range",
           "grid_read_outs", "grid_cdf", "grid_quantiles"]

_OUT = {"Fx": 0, "Fy": 1, "Mz": 2}


def oracle_prior_range(mu_mode: str) -> tuple[float, float]:
    """The uniform prior's range: the data's own for continuous friction; the levels' bins
    for the paper's 10 discrete levels."""
    return (0.1, 1.0) if mu_mode == "continuous" else (0.05, 1.05)


@dataclass(frozen=True)
class GridPosterior:
    """A posterior of mu per row on a shared grid, with read-outs at the truth."""

    grid: np.ndarray  # (G,)
    density: np.ndarray  # (N, G), normalized by the trapezoid rule
    mean: np.ndarray
    sd: np.ndarray
    nll: np.ndarray | None  # -log p(mu_true | data), NaN-free when truth given
    pit: np.ndarray | None  # P(mu <= mu_true | data)
    log_evidence: np.ndarray | None = None  # log of the normalizer, when it is p(F)

    def cdf(self) -> np.ndarray:
        """(N, G) cumulative distribution on the grid."""
        return grid_cdf(self.grid, self.density)

    def quantiles(self, taus: np.ndarray) -> np.ndarray:
        """(N, T) quantiles at levels ``taus``."""
        return grid_quantiles(self.grid, self.density, taus)


def grid_cdf(grid: np.ndarray, density: np.ndarray) -> np.ndarray:
    """(N, G) trapezoid CDF of densities (N, G) on ``grid``."""
    steps = 0.5 * (density[:, 1:] + density[:, :-1]) * np.diff(grid)
    return np.concatenate([np.zeros((len(density), 1)), np.cumsum(steps, axis=1)], axis=1)


def grid_quantiles(grid: np.ndarray, density: np.ndarray, taus: np.ndarray) -> np.ndarray:
    """(N, T) quantiles of densities on ``grid`` (the CDF renormalized to end at 1)."""
    cdf = grid_cdf(grid, density)
    cdf = cdf / np.maximum(cdf[:, -1:], 1e-12)
    return np.stack([np.interp(taus, c, grid) for c in cdf])


@cache  # computed once per size, not once per chunk of rows
def _nodes(n: int) -> tuple[np.ndarray, np.ndarray]:
    x, w = hermegauss(n)
    return x, w / w.sum()


def _state_nodes(inputs: torch.Tensor, rel: float, fz_std: float,
                 nodes: tuple[int, int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Candidate true states (n, K, 3) and log weights (K,) given measured ``inputs``."""
    (ek, wk), (ea, wa), (ef, wf) = (_nodes(k) for k in nodes)
    dt = inputs.dtype
    ek_t, ea_t, ef_t = (torch.as_tensor(e, dtype=dt) for e in (ek, ea, ef))
    # flat prior on the true slip: p(x | x_meas) d x  ~  phi(e) / |1 + r e| d e
    lk = torch.as_tensor(np.log(wk) - np.log(np.abs(1 + rel * ek)), dtype=dt)
    la = torch.as_tensor(np.log(wa) - np.log(np.abs(1 + rel * ea)), dtype=dt)
    lf = torch.as_tensor(np.log(wf), dtype=dt)
    lk, la = lk - torch.logsumexp(lk, 0), la - torch.logsumexp(la, 0)
    kap = inputs[:, None, 0] / (1 + rel * ek_t)  # (n, nk)
    alp = inputs[:, None, 1] / (1 + rel * ea_t)
    fz = (inputs[:, None, 2] - fz_std * ef_t).clamp(min=1.0)
    K = (len(ek), len(ea), len(ef))
    states = torch.stack(torch.broadcast_tensors(
        kap[:, :, None, None].expand(-1, *K), alp[:, None, :, None].expand(-1, *K),
        fz[:, None, None, :].expand(-1, *K)), dim=-1).reshape(len(inputs), -1, 3)
    logw = (lk[:, None, None] + la[None, :, None] + lf[None, None, :]).reshape(-1)
    return states, logw


def _loglik(tire: TireParams, states: torch.Tensor, obs: torch.Tensor, mu: torch.Tensor,
            observe: Sequence[str], stds: torch.Tensor, logw: torch.Tensor,
            mf_dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """log p(obs | mu) (n, G) marginalizing the K state nodes; mu is (n, G)."""
    m = mu[:, None, :].to(mf_dtype)
    st = states.to(mf_dtype)
    # the Magic Formula in float32 (within 1e-4 relative of float64, i.e. < 1 N against
    # 100 N of sensor noise) at half the cost; the log densities are summed in float64
    o = magic_formula(tire, st[..., 2:3], st[..., 0:1], st[..., 1:2], LMUX=m, LMUY=m,
                      dtype=mf_dtype, moment="Mz" in observe)  # the forces: a third less
    ll = 0.0
    for j, f in enumerate(observe):
        z = (obs[:, None, None, j] - o[_OUT[f]].to(states.dtype)) / stds[j]
        ll = ll - 0.5 * z * z
    ll = ll - torch.log(stds).sum() - 0.5 * len(observe) * np.log(2 * np.pi)
    return torch.logsumexp(ll + logw[None, :, None], dim=1)


def exact_posterior(tire: TireParams, inputs: np.ndarray, obs: np.ndarray,
                    observe: Sequence[str], force_std: float, mz_std: float,
                    slip_rel_std: float, mu_range: tuple[float, float] = (0.05, 1.05),
                    grid_size: int = 201, noisy_inputs: bool = True,
                    nodes: tuple[int, int, int] = (5, 5, 3), mu_true: np.ndarray | None = None,
                    chunk: int | None = None, progress: bool = False) -> GridPosterior:
    """Grid posterior of mu per row under the true tire and noise (see module docstring).

    ``inputs`` (N, 3) = [kappa, alpha, Fz]: measured (noisy_inputs=True) or noise-free;
    ``obs`` (N, k) measured forces in the order of ``observe``; ``chunk`` rows at a time
    (default: as many as fit :data:`~rfe_pyro.data.tensors.CHUNK_BYTES`).
    """
    lo, hi = mu_range
    if not 0 < lo < hi:
        raise ValueError("mu_range must satisfy 0 < low < high")
    x = torch.tensor(np.asarray(inputs, dtype=np.float64))
    y = torch.tensor(np.asarray(obs, dtype=np.float64))
    if x.ndim != 2 or x.shape[1] != 3 or y.shape != (len(x), len(observe)):
        raise ValueError("inputs must be (N, 3) and obs (N, len(observe))")
    grid = torch.linspace(lo, hi, grid_size, dtype=torch.float64)
    stds = torch.tensor([mz_std if f == "Mz" else force_std for f in observe],
                        dtype=torch.float64)
    # results go into arrays allocated once: small per-chunk tensors kept alive between the
    # large temporaries fragment the heap (measured: 3.6 GB instead of 0.7 GB for 20k rows)
    n = len(x)
    out = {"density": np.empty((n, grid_size), np.float32),
           **{k: np.empty(n) for k in ("mean", "sd", "nll", "pit")}}
    truth = None if mu_true is None else torch.tensor(np.asarray(mu_true, dtype=np.float64))
    state_nodes = int(np.prod(nodes)) if noisy_inputs else 1
    chunk = chunk or rows_per_chunk(state_nodes * (grid_size + 1), 8)
    it = range(0, len(x), chunk)
    with torch.no_grad():
        for i in tqdm(it, desc="oracle", disable=not progress, mininterval=1.0):
            xi, yi = x[i: i + chunk], y[i: i + chunk]
            if noisy_inputs:
                states, logw = _state_nodes(xi, slip_rel_std, force_std, nodes)
            else:
                states, logw = xi[:, None, :], torch.zeros(1, dtype=torch.float64)
            mu = grid.expand(len(xi), -1)
            if truth is not None:
                mu = torch.cat([mu, truth[i: i + chunk, None].clamp(lo, hi)], dim=1)
            ll = _loglik(tire, states, yi, mu, observe, stds, logw)
            ti = None if truth is None else truth[i: i + chunk].clamp(lo, hi)
            for k, v in grid_read_outs(grid, ll, ti).items():
                if k in out:
                    out[k][i: i + chunk] = v.numpy()
    if truth is None:
        out["nll"] = out["pit"] = None
    return GridPosterior(grid.numpy(), out["density"], out["mean"], out["sd"], out["nll"],
                         out["pit"])


def grid_read_outs(grid: torch.Tensor, logpost: torch.Tensor,
                   truth: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Normalize an unnormalized log posterior on ``grid`` (n, G) (plus, when ``truth`` is
    given, its value at the truth as a last column) by the trapezoid rule; return density,
    mean, sd and, with the truth, -log density and CDF there."""
    G = len(grid)
    lg = logpost[:, :G]
    trap = torch.diff(grid, prepend=grid[:1]) / 2 + torch.diff(grid, append=grid[-1:]) / 2
    logz = torch.logsumexp(lg + torch.log(trap), dim=1, keepdim=True)
    dens = torch.exp(lg - logz)
    mean = (dens * grid * trap).sum(1)
    var = (dens * (grid - mean[:, None]) ** 2 * trap).sum(1)
    out = {"density": dens.float(), "mean": mean, "sd": var.clamp(min=0).sqrt(),
           "log_norm": logz[:, 0]}
    if truth is not None:
        log_t = logpost[:, -1] - logz[:, 0]
        out["nll"] = -log_t
        out["pit"] = _cdf_at(grid, dens, truth, torch.exp(log_t))
    return out


def _cdf_at(grid: torch.Tensor, dens: torch.Tensor, t: torch.Tensor,
            dens_t: torch.Tensor) -> torch.Tensor:
    """Trapezoid CDF at t, using the exact density at t for the last partial step."""
    steps = 0.5 * (dens[:, 1:] + dens[:, :-1]) * (grid[1:] - grid[:-1])
    cum = torch.cat([torch.zeros(len(dens), 1, dtype=dens.dtype), steps.cumsum(1)], dim=1)
    j = torch.searchsorted(grid, t.clamp(grid[0], grid[-1]).contiguous(), right=True) - 1
    j = j.clamp(0, len(grid) - 2)
    g0 = grid[j]
    d0 = dens.gather(1, j[:, None])[:, 0]
    part = 0.5 * (d0 + dens_t) * (t.clamp(grid[0], grid[-1]) - g0)
    return (cum.gather(1, j[:, None])[:, 0] + part).clamp(0.0, 1.0)


@dataclass(frozen=True)
class DiscretePosterior:
    """Posterior probability of each hypothesis (paper eq. 2) and its read-outs."""

    levels: np.ndarray
    probs: np.ndarray  # (N, J)
    mean: np.ndarray
    sd: np.ndarray
    nll: np.ndarray | None  # under the piecewise-uniform density (mass / bin width)
    pit: np.ndarray | None


def discrete_bayes(tire: TireParams, inputs: np.ndarray, obs: np.ndarray,
                   observe: Sequence[str], force_std: float, mz_std: float,
                   levels: Sequence[float] = tuple(np.round(np.arange(1, 11) / 10, 1)),
                   mu_true: np.ndarray | None = None, chunk: int = 4096) -> DiscretePosterior:
    """The paper's eq. (2): uniform prior on J hypotheses, force noise only."""
    lv = np.asarray(levels, dtype=np.float64)
    if lv.ndim != 1 or len(lv) < 2 or np.any(np.diff(lv) <= 0):
        raise ValueError("levels must be >= 2 increasing values")
    x = torch.tensor(np.asarray(inputs, dtype=np.float64))
    y = torch.tensor(np.asarray(obs, dtype=np.float64))
    stds = torch.tensor([mz_std if f == "Mz" else force_std for f in observe],
                        dtype=torch.float64)
    lvt = torch.as_tensor(lv)
    logp = []
    with torch.no_grad():
        for i in range(0, len(x), chunk):
            xi = x[i: i + chunk]
            ll = _loglik(tire, xi[:, None, :], y[i: i + chunk], lvt.expand(len(xi), -1),
                         observe, stds, torch.zeros(1, dtype=torch.float64))
            logp.append(ll - torch.logsumexp(ll, 1, keepdim=True))
    lp = torch.cat(logp).numpy()
    probs = np.exp(lp)
    mean = probs @ lv
    sd = np.sqrt(np.clip(probs @ lv**2 - mean**2, 0, None))
    nll = pit = None
    if mu_true is not None:
        edges = np.concatenate([[lv[0] - (lv[1] - lv[0]) / 2], (lv[1:] + lv[:-1]) / 2,
                                [lv[-1] + (lv[-1] - lv[-2]) / 2]])
        t = np.clip(np.asarray(mu_true, dtype=float), edges[0], edges[-1])
        j = np.clip(np.searchsorted(edges, t, side="right") - 1, 0, len(lv) - 1)
        width = np.diff(edges)
        rows = np.arange(len(t))
        nll = -(lp[rows, j] - np.log(width[j]))
        below = np.concatenate([np.zeros((len(t), 1)), np.cumsum(probs, 1)], 1)[rows, j]
        pit = np.clip(below + probs[rows, j] * (t - edges[j]) / width[j], 0, 1)
    return DiscretePosterior(lv, probs, mean, sd, nll, pit)
