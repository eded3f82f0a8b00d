"""The figure of friction over time marks the stretches a reader must not take at face value."""

from __future__ import annotations

import numpy as np
import pandas as pd

from rfe_pyro.plots.field import plot_mu_over_time

_MARKS = {"beyond the training states", "not estimated"}


def _est(n: int = 300) -> pd.DataFrame:
    rng = np.random.default_rng(0)
    mean = 0.6 + 0.05 * rng.standard_normal(n)
    return pd.DataFrame({"t": np.arange(n) / 100, "mu_mean": mean, "mu_q05": mean - 0.1,
                         "mu_q95": mean + 0.1, "excitation": rng.uniform(0.1, 5, n),
                         "mu": 0.6})


def _labels(est: pd.DataFrame) -> set[str]:
    ax = plot_mu_over_time(est).axes[0]
    return {h.get_label() for h in ax.get_legend_handles_labels()[0]}


def test_stretches_beyond_the_training_and_unestimated_are_shaded_and_only_they() -> None:
    est = _est()
    assert not _labels(est) & _MARKS  # a log without the columns
    est["beyond_training"], est["valid"] = False, True
    assert not _labels(est) & _MARKS  # nothing to mark
    est.loc[50:80, "beyond_training"] = True
    assert _labels(est) & _MARKS == {"beyond the training states"}
    est.loc[200:210, ["mu_mean", "mu_q05", "mu_q95"]] = np.nan
    est.loc[200:210, "valid"] = False
    assert _labels(est) & _MARKS == _MARKS


def test_the_fused_panels_by_rate_title_their_coverage() -> None:
    from rfe_pyro.plots.field import plot_fused_by_rate

    est = _est(100)
    est["mu_fused_mean"], est["mu_fused_q05"], est["mu_fused_q95"] = 0.6, 0.55, 0.65
    narrow = est.assign(mu_fused_q05=0.7, mu_fused_q95=0.8)  # misses the truth everywhere
    fig = plot_fused_by_rate({("10 Hz", "a"): est, ("10 Hz", "b"): narrow,
                              ("1000 Hz", "b"): est})
    titles = [ax.get_title() for ax in fig.axes if ax.get_visible()]
    assert titles == ["10 Hz, a: 90 % covers 100 %", "10 Hz, b: 90 % covers 0 %",
                      "1000 Hz, b: 90 % covers 100 %"]
    assert len(fig.axes) == 4  # the panel with no sequence is left empty
