"""Training curves."""

from __future__ import annotations

from collections.abc import Mapping

from matplotlib.figure import Figure

__all__ = ["plot_loss"]


def plot_loss(history: Mapping) -> Figure:
    """Negative ELBO per row (train, smoothed; validation on held-out runs) against step."""
    fig = Figure(figsize=(7, 4), layout="constrained")
    ax = fig.subplots()
    ax.plot(history["steps"], history["train_loss"], label="train (running mean)")
    if history.get("val_steps"):
        ax.plot(history["val_steps"], history["val_loss"], "o-", ms=3,
                label="validation (held-out runs)")
        ax.axvline(history.get("best_step", 0), color="k", ls=":", lw=1, label="best")
    ax.set(xlabel="SVI step", ylabel="-ELBO per row [nats]", title="Training loss")
    lo = min(history["train_loss"][len(history["train_loss"]) // 10:] or history["train_loss"])
    ax.set_ylim(bottom=lo - 0.5, top=max(history["train_loss"][: 3] + [lo + 3]))
    ax.grid(alpha=0.3)
    ax.legend()
    return fig
