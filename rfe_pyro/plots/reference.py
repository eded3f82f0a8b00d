"""Figures of the VI-vs-NUTS-vs-exact comparison."""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure
from scipy import stats

from rfe_pyro.data.schema import excitation

__all__ = ["plot_intervals", "plot_gaps_khat", "plot_sbc"]


def _excitation(inputs: np.ndarray) -> np.ndarray:
    return excitation(inputs[:, 0], inputs[:, 1])


def plot_intervals(inputs: np.ndarray, nuts: np.ndarray, vi_lo: np.ndarray,
                   vi_hi: np.ndarray, exact_mean: np.ndarray) -> Figure:
    """NUTS and VI central 95 % intervals per row, sorted by excitation. ``vi_lo``, ``vi_hi``:
    the guide's own 2.5 and 97.5 % quantiles (its icdf), so any family is drawn right."""
    e = _excitation(inputs)
    order = np.argsort(e)
    x = np.arange(len(order))
    lo, hi = np.quantile(nuts[:, order], [0.025, 0.975], axis=0)
    fig = Figure(figsize=(12, 4.5), layout="constrained")
    ax = fig.subplots()
    ax.vlines(x - 0.15, lo, hi, color="C1", lw=1.5, label="NUTS 95 %")
    ax.vlines(x + 0.15, vi_lo[order], vi_hi[order], color="C0", lw=1.5, label="VI 95 %")
    ax.plot(x, exact_mean[order], "k.", ms=3, label="exact mean (quadrature)")
    ax.set(xlabel="rows sorted by excitation |(kappa/0.02, alpha/0.05)| (low -> high)",
           ylabel="mu", title="Amortized VI vs NUTS under the same trained model")
    ax.legend()
    return fig


def plot_gaps_khat(inputs: np.ndarray, amortization: np.ndarray, approximation: np.ndarray,
                   khat: np.ndarray) -> Figure:
    """Amortization and approximation gaps (nats) and PSIS k-hat against excitation."""
    e = np.maximum(_excitation(inputs), 1e-3)
    fig = Figure(figsize=(12, 4.2), layout="constrained")
    ax = fig.subplots(1, 2)
    ax[0].scatter(e, amortization, s=8, label="amortization gap")
    ax[0].scatter(e, approximation, s=8, label="approximation gap")
    ax[0].set(xscale="log", xlabel="excitation", ylabel="nats", title="Gaps (Cremer et al.)")
    ax[0].legend()
    ax[1].scatter(e, khat, s=8, c=np.where(khat > 0.7, "C3", "C0"))
    ax[1].axhline(0.7, color="C3", ls="--", lw=1, label="k-hat = 0.7")
    ax[1].set(xscale="log", xlabel="excitation", ylabel="Pareto k-hat",
              title="PSIS: where the amortized posterior should not be trusted")
    ax[1].legend()
    return fig


def plot_sbc(ranks: np.ndarray, num_draws: int, z: np.ndarray,
             contraction: np.ndarray, bins: int = 20) -> Figure:
    """SBC rank histogram with a 99 % band, ECDF difference with a band, z vs contraction."""
    fig = Figure(figsize=(14, 4.2), layout="constrained")
    ax = fig.subplots(1, 3)
    R = len(ranks)
    ax[0].hist(ranks, bins=bins, range=(0, num_draws + 1), color="C0", alpha=0.8)
    lo, hi = stats.binom.ppf([0.005, 0.995], R, 1 / bins)
    ax[0].axhspan(lo, hi, color="0.8", alpha=0.6, label="99 % band (uniform)")
    ax[0].set(xlabel="rank of the truth", ylabel="count", title="SBC rank histogram")
    ax[0].legend()
    u = np.sort(ranks / (num_draws + 1))
    grid = np.linspace(0, 1, 201)
    ecdf = np.searchsorted(u, grid, side="right") / R
    band = 1.36 / np.sqrt(R)  # 95 % Kolmogorov-Smirnov band
    ax[1].plot(grid, ecdf - grid, "C0")
    ax[1].fill_between(grid, -band, band, color="0.8", alpha=0.6, label="95 % KS band")
    ax[1].set(xlabel="fractional rank", ylabel="ECDF - uniform", title="SBC ECDF difference")
    ax[1].legend()
    ax[2].scatter(contraction, z, s=5, alpha=0.5)
    ax[2].axhline(0, color="k", lw=0.5)
    ax[2].set(xlabel="posterior contraction 1 - var/prior var", ylabel="z-score",
              title="z-score vs contraction", xlim=(-0.1, 1.05))
    return fig
