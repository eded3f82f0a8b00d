"""The paper's evaluation figures (Figs. 4, 5, 6, 9) and a calibration plot.

Inputs are the per-row tables of :func:`rfe_pyro.evaluate.evaluate` (and, for Fig. 9, the
model itself, whose likelihood gives the learned curves).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import numpy as np
import pandas as pd
import torch
from matplotlib.figure import Figure
from torch import nn

__all__ = ["plot_slip_bins", "plot_force_bins", "plot_error_histogram", "plot_tire_fit",
           "plot_calibration", "slip_bins"]

EDGES = np.logspace(-5, 0, 11)


def slip_bins(df: pd.DataFrame, value: np.ndarray, reduce: Callable[[np.ndarray], float],
              min_count: int = 20) -> np.ndarray:
    """(alpha bins, kappa bins) array of ``reduce(value)`` over log-spaced |kappa| x |alpha|
    bins of the measured slips; NaN where a bin holds fewer than ``min_count`` rows."""
    k = np.clip(np.abs(df["kappa"].to_numpy()), EDGES[0], EDGES[-1] * 0.999)
    a = np.clip(np.abs(df["alpha"].to_numpy()), EDGES[0], EDGES[-1] * 0.999)
    ik = np.searchsorted(EDGES, k, side="right") - 1
    ia = np.searchsorted(EDGES, a, side="right") - 1
    out = np.full((len(EDGES) - 1, len(EDGES) - 1), np.nan)
    for i in range(len(EDGES) - 1):
        for j in range(len(EDGES) - 1):
            sel = (ia == i) & (ik == j)
            if sel.sum() >= min_count:
                out[i, j] = reduce(value[sel])
    return out


def _heat(fig: Figure, ax, grid: np.ndarray, title: str, cmap: str = "viridis",
          vmin: float | None = None, vmax: float | None = None) -> None:
    m = ax.pcolormesh(EDGES, EDGES, np.ma.masked_invalid(grid), cmap=cmap, vmin=vmin, vmax=vmax)
    ax.set(xscale="log", yscale="log", xlabel="|kappa| [-]", ylabel="|alpha| [rad]",
           title=title)
    # no minor ticks: over five decades they fall between the bins' half-decade edges, and
    # their unlabelled Tick artists were three quarters of the figure's drawing time
    ax.minorticks_off()
    fig.colorbar(m, ax=ax)


def plot_slip_bins(table: pd.DataFrame) -> Figure:
    """Fig. 4a-d: mean absolute error, mean sd, MSLL and 95 % coverage of mu per slip bin."""
    fig = Figure(figsize=(12, 9), layout="constrained")
    ax = fig.subplots(2, 2)
    err = np.abs(table["mu_loc"] - table["mu"]).to_numpy()
    inside = (np.abs(table["mu_pit"] - 0.5) <= 0.475).to_numpy().astype(float)
    _heat(fig, ax[0, 0], slip_bins(table, err, np.mean), "(a) mean |error| of mu", vmin=0)
    _heat(fig, ax[0, 1], slip_bins(table, table["mu_scale"].to_numpy(), np.mean),
          "(b) mean posterior sd", vmin=0)
    _heat(fig, ax[1, 0], slip_bins(table, table["mu_nll"].to_numpy(), np.mean),
          "(c) MSLL (mean -log q(mu_GT))", cmap="magma")
    _heat(fig, ax[1, 1], slip_bins(table, inside, np.mean), "(d) share in 95 % interval",
          cmap="RdYlGn", vmin=0.8, vmax=1.0)
    fig.suptitle(f"Friction estimates per slip bin ({len(table):,} rows; empty: < 20 rows)")
    return fig


def plot_force_bins(table: pd.DataFrame, observe: Sequence[str] = ("Fx", "Fy")) -> Figure:
    """Fig. 5: mean |error| and mean sd of the tire model's forces (at the true mu) per bin."""
    fig = Figure(figsize=(12, 4.5 * len(observe)), layout="constrained")
    ax = fig.subplots(len(observe), 2, squeeze=False)
    for r, f in enumerate(observe):
        truth = table[f"{f}_true"] if f"{f}_true" in table else table[f]
        err = np.abs(table[f"{f}_loc"] - truth).to_numpy()
        _heat(fig, ax[r, 0], slip_bins(table, err, np.mean), f"mean |error| of {f} [N]", vmin=0)
        _heat(fig, ax[r, 1], slip_bins(table, table[f"{f}_scale"].to_numpy(), np.mean),
              f"mean predictive sd of {f} [N]", vmin=0)
    fig.suptitle("Probabilistic tire model p(F | mu_GT, state) on test data")
    return fig


def plot_error_histogram(table: pd.DataFrame) -> Figure:
    """Fig. 6: |error| of the probabilistic (posterior mean) vs the deterministic estimator,
    with the mean posterior sd in each error bin."""
    fig = Figure(figsize=(8, 4.5), layout="constrained")
    ax = fig.subplots()
    edges = np.linspace(0, 0.9, 19)
    e_prob = np.abs(table["mu_loc"] - table["mu"]).to_numpy()
    ax.hist(e_prob, bins=edges, alpha=0.6, label="probabilistic (posterior mean)")
    if "mu_det" in table:
        ax.hist(np.abs(table["mu_det"] - table["mu"]).to_numpy(), bins=edges, alpha=0.6,
                label="deterministic (L2)")
    ax.set(yscale="log", xlabel="|estimate - mu_GT|", ylabel="rows")
    ax2 = ax.twinx()
    idx = np.digitize(e_prob, edges) - 1
    sd = [table["mu_scale"].to_numpy()[idx == i].mean() if (idx == i).sum() > 5 else np.nan
          for i in range(len(edges) - 1)]
    ax2.plot(0.5 * (edges[1:] + edges[:-1]), sd, "k.-", label="mean posterior sd")
    ax2.set_ylabel("mean posterior sd")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, loc="upper right")
    ax.set_title("Estimation error: probabilistic vs deterministic")
    return fig


def plot_tire_fit(model: nn.Module, table: pd.DataFrame, mu: float = 0.4,
                  loads: Sequence[float] | None = None) -> Figure:
    """Fig. 9: the learned tire model's mean (+-2 sd) against data at three loads on one
    surface (rows with that mu and Fz within +-1000 N)."""
    levels = np.unique(table["mu"].round(2))
    mu = float(levels[np.argmin(np.abs(levels - mu))])
    surf = table[np.isclose(table["mu"], mu, atol=0.005)]
    if loads is None:
        loads = np.quantile(table["Fz"], [0.15, 0.5, 0.85]).round(-1)
    fig = Figure(figsize=(13, 4.2 * 2), layout="constrained")
    ax = fig.subplots(2, len(loads), squeeze=False)
    sweep = torch.linspace(-0.25, 0.25, 201)
    for c, fz in enumerate(loads):
        near = surf[(surf["Fz"] - fz).abs() < 1000]
        for r, (slip, f, other, tol) in enumerate((("kappa", "Fx", "alpha", 0.01),
                                                   ("alpha", "Fy", "kappa", 0.005))):
            pts = near[near[other].abs() < tol]
            a = ax[r, c]
            a.plot(pts[slip], pts[f] / 1e3, ".", ms=2, alpha=0.4, color="0.4",
                   label=f"data (n={len(pts)})")
            x = torch.zeros(201, 3)
            x[:, 0 if slip == "kappa" else 1] = sweep * (1 if slip == "kappa" else 0.8)
            x[:, 2] = float(fz)
            with torch.no_grad():
                lik = model.likelihood_dist(torch.full((201,), mu), x)
            j = list(model.observe).index(f)
            m, s = lik.mean[:, j].numpy() / 1e3, lik.variance[:, j].sqrt().numpy() / 1e3
            xs = x[:, 0 if slip == "kappa" else 1].numpy()
            a.plot(xs, m, "C0", label="learned mean")
            a.fill_between(xs, m - 2 * s, m + 2 * s, color="C0", alpha=0.2, label="+-2 sd")
            a.set(xlabel=f"{slip} [{'-' if slip == 'kappa' else 'rad'}]", ylabel=f"{f} [kN]",
                  title=f"{f}: Fz = {fz:.0f} N, |{other}| < {tol}")
            a.grid(alpha=0.3)
            a.legend(fontsize=7)
    fig.suptitle(f"Learned tire model vs data on the mu = {mu:g} surface")
    return fig


def plot_calibration(curves: Mapping[str, Mapping[str, Sequence[float]]]) -> Figure:
    """Empirical vs nominal coverage of central intervals, one line per method."""
    fig = Figure(figsize=(5.5, 5), layout="constrained")
    ax = fig.subplots()
    ax.plot([0, 1], [0, 1], "k:", lw=1, label="calibrated")
    for name, c in curves.items():
        ax.plot(c["nominal"], c["empirical"], label=name)
    ax.set(xlabel="nominal coverage", ylabel="empirical coverage", xlim=(0, 1), ylim=(0, 1),
           title="Calibration of mu intervals (test)")
    ax.grid(alpha=0.3)
    ax.legend()
    return fig
