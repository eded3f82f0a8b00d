"""Friction over time on a log: per-sample and fused posteriors, with the truth if known."""

from __future__ import annotations

import itertools

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

__all__ = ["plot_mu_over_time", "plot_fused_by_rate"]


def plot_mu_over_time(est: pd.DataFrame, title: str = "") -> Figure:
    """mu over time for one sequence of ``rfe estimate``'s output: the per-sample posterior
    mean with its 90 % band (light), the fused one (dark) and ``mu`` (the truth) if present;
    shaded, the times whose rows lie beyond the run's training states (``beyond_training``:
    extrapolations) and whose rows were not estimated (``valid`` False); below, the
    excitation level (samples under 1 carry little information)."""
    t = est["t"].to_numpy() if "t" in est else np.arange(len(est), dtype=float)
    fig = Figure(figsize=(9, 5.2), constrained_layout=True)
    ax, ex = fig.subplots(2, 1, sharex=True, height_ratios=(3, 1))
    ax.fill_between(t, est["mu_q05"], est["mu_q95"], color="tab:blue", alpha=0.15, lw=0,
                    label="per sample, 90 %")
    ax.plot(t, est["mu_mean"], color="tab:blue", lw=0.4, alpha=0.6, label="per sample, mean")
    if "mu_fused_mean" in est:
        ax.fill_between(t, est["mu_fused_q05"], est["mu_fused_q95"], color="tab:orange",
                        alpha=0.35, lw=0, label="fused, 90 %")
        ax.plot(t, est["mu_fused_mean"], color="tab:orange", lw=1.4, label="fused, mean")
    if "mu" in est:
        ax.plot(t, est["mu"], color="k", lw=1.2, ls="--", label="true mu")
    for column, flagged, color, label in (("beyond_training", True, "tab:red",
                                           "beyond the training states"),
                                          ("valid", False, "0.5", "not estimated")):
        if column in est and (mask := est[column].to_numpy() == flagged).any():
            # one collection for every stretch, however many (the axis' full height)
            ax.fill_between(t, 0, 1, where=mask, step="mid", color=color, alpha=0.15, lw=0,
                            transform=ax.get_xaxis_transform(), label=label)
    ax.set_ylabel("friction mu")
    ax.set_ylim(0, 1.5)
    ax.legend(loc="upper right", fontsize=8, ncols=3)
    ax.set_title(title or "friction estimate over time")
    ex.semilogy(t, np.maximum(est["excitation"].to_numpy(), 1e-3), color="0.4", lw=0.5)
    ex.axhline(1.0, color="tab:red", lw=0.8, ls=":")
    ex.set_ylabel("excitation")
    ex.set_xlabel("time [s]" if "t" in est else "sample")
    return fig


def plot_fused_by_rate(panels: dict[tuple[str, str], pd.DataFrame]) -> Figure:
    """The fused posterior of one sequence logged at several rates, read two ways: a grid of
    panels, a row per rate and a column per reading (``panels[(rate, reading)]`` one
    sequence of ``rfe estimate``'s output), each the fused mean with its 90 % band and the
    true ``mu``."""
    rates = list(dict.fromkeys(r for r, _ in panels))
    readings = list(dict.fromkeys(k for _, k in panels))
    fig = Figure(figsize=(4.6 * len(readings), 2.3 * len(rates) + 0.4), constrained_layout=True)
    axes = fig.subplots(len(rates), len(readings), sharex=True, sharey=True, squeeze=False)
    for (i, rate), (j, reading) in itertools.product(enumerate(rates), enumerate(readings)):
        ax, est = axes[i, j], panels.get((rate, reading))
        if est is None:
            ax.set_visible(False)
            continue
        t = est["t"].to_numpy()
        inside = ((est["mu_fused_q05"] <= est["mu"]) & (est["mu"] <= est["mu_fused_q95"])).mean()
        ax.fill_between(t, est["mu_fused_q05"], est["mu_fused_q95"], color="tab:orange",
                        alpha=0.35, lw=0, label="fused, 90 %")
        ax.plot(t, est["mu_fused_mean"], color="tab:orange", lw=1.2, label="fused, mean")
        ax.plot(t, est["mu"], color="k", lw=1.0, ls="--", label="true mu")
        ax.set_title(f"{rate}, {reading}: 90 % covers {100 * inside:.0f} %", fontsize=9)
        ax.set_ylim(0, 1.3)
        if j == 0:
            ax.set_ylabel("friction mu")
        if i == len(rates) - 1:
            ax.set_xlabel("time (s)")
    axes[0, 0].legend(loc="upper right", fontsize=7)
    return fig
