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
