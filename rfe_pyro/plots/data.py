"""Dataset figures: train vs test slip coverage (the paper's Fig. 3), per-maneuver overview."""

from __future__ import annotations

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from rfe_pyro.data.schema import LOW_EXCITATION

__all__ = ["plot_coverage", "plot_maneuver_overview"]

_EDGES = np.logspace(-5, 0, 41)


def _log_abs(x: pd.Series) -> np.ndarray:
    return np.clip(np.abs(x.to_numpy()), _EDGES[0], _EDGES[-1])


def plot_coverage(train: pd.DataFrame, test: pd.DataFrame, kappa: str = "kappa",
                  alpha: str = "alpha") -> Figure:
    """2-D histograms of |kappa| x |alpha| (log-log) for train and test, share of rows."""
    fig = Figure(figsize=(11, 4.4), layout="constrained")
    axes = fig.subplots(1, 2, sharey=True)
    for ax, (name, df) in zip(axes, (("train", train), ("test", test)), strict=True):
        h, _, _ = np.histogram2d(_log_abs(df[kappa]), _log_abs(df[alpha]), bins=(_EDGES, _EDGES))
        share = h.T / max(h.sum(), 1)
        m = ax.pcolormesh(_EDGES, _EDGES, np.ma.masked_equal(share, 0), cmap="viridis",
                          norm="log", vmin=1e-5, vmax=1e-1)
        runs = f", {df['run_id'].nunique()} runs" if "run_id" in df else ""
        ax.set(xscale="log", yscale="log", xlabel="|kappa| [-]",
               title=f"{name}: {len(df):,} rows{runs}")
        ax.axvline(LOW_EXCITATION["kappa"], color="w", lw=0.8, ls="--")
        ax.axhline(LOW_EXCITATION["alpha"], color="w", lw=0.8, ls="--")
    axes[0].set_ylabel("|alpha| [rad]")
    fig.colorbar(m, ax=axes, label="share of rows")
    fig.suptitle("Slip coverage (dashed: low-excitation limits |kappa| = 0.02, |alpha| = 0.05)")
    return fig


def plot_maneuver_overview(df: pd.DataFrame) -> Figure:
    """Per maneuver: distribution of |kappa|, |alpha| and the friction levels driven on."""
    mans = sorted(df["maneuver"].unique())
    fig = Figure(figsize=(12, 4.2), layout="constrained")
    ax = fig.subplots(1, 3)
    pos = np.arange(len(mans))
    for j, (col, label) in enumerate((("kappa", "|kappa| [-]"), ("alpha", "|alpha| [rad]"))):
        data = [np.clip(np.abs(df.loc[df.maneuver == m, col].to_numpy()), 1e-6, None)
                for m in mans]
        ax[j].boxplot(data, positions=pos, whis=(5, 95), showfliers=False)
        ax[j].set(yscale="log", ylabel=label, title=f"{label.split()[0]} per maneuver (5-95 %)")
        ax[j].set_xticks(pos, mans, rotation=60)
    counts = df.groupby(["maneuver", "mu"]).size().unstack(fill_value=0).reindex(mans)
    bottom = np.zeros(len(mans))
    cmap = __import__("matplotlib").colormaps["viridis"]
    for mu_val in counts.columns:
        ax[2].bar(pos, counts[mu_val].to_numpy(), bottom=bottom, color=cmap(float(mu_val)),
                  width=0.8)
        bottom += counts[mu_val].to_numpy()
    ax[2].set_xticks(pos, mans, rotation=60)
    ax[2].set(ylabel="rows", title="rows per road friction (dark = low mu)")
    return fig
