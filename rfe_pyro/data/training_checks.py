"""What a training table may hold that trains without error and still misleads: checks that
warn (the table is the user's to judge) rather than refuse.

- Rows repeated exactly (the same run, wheel, time, slips, load and forces): a table
  appended to itself, or a logger that wrote a buffer twice, counts each repeated sample's
  evidence twice, and the held-out split can hold copies of fitted rows.
- Labels of one friction only (or nearly): the estimator is fitted to one road, and the
  state prior it learns from the labels (the posterior recipe's) pulls every estimate
  towards it; on another road its answers are extrapolations no check of the run has seen.
"""

from __future__ import annotations

from collections.abc import Sequence

import pandas as pd

__all__ = ["training_warnings", "REPEATED_WARN_SHARE", "LABEL_SPAN_MIN"]

#: repeated rows from this share of the table on are warned of (the simulator's tables and a
#: log of distinct samples have none)
REPEATED_WARN_SHARE = 0.01
#: labels spanning less friction than this are warned of (the paper's ten levels span 0.1-1.0;
#: a dry road and a wet one differ by 0.3 or more)
LABEL_SPAN_MIN = 0.1


def training_warnings(df: pd.DataFrame, observe: Sequence[str]) -> list[str]:
    """One line per check that fires on the training table ``df`` (its state, the observed
    forces ``observe`` and ``mu``; ``run_id``, ``wheel`` and ``t`` where it has them), in
    the order above; empty for a table of distinct rows and labels of several roads."""
    out = []
    key = [c for c in ("run_id", "wheel", "t") if c in df.columns]
    key += ["kappa", "alpha", "Fz", *observe]
    if (n := int(df.duplicated(key).sum())) >= REPEATED_WARN_SHARE * len(df) and n:
        out.append(f"{n:,} rows ({100 * n / len(df):.1f} %) repeat an earlier row exactly "
                   f"({', '.join(key)}): a table appended to itself, or a logger that wrote "
                   "a buffer twice? Each repeat counts its sample's evidence twice, and "
                   "validation may score copies of fitted rows; drop them "
                   "(pandas: df.drop_duplicates())")
    mu = df["mu"].dropna()  # a row without mu is an unlabelled row: no label to judge
    if len(mu) and (span := round(float(mu.max() - mu.min()), 9)) < LABEL_SPAN_MIN:  # 0.9-0.8
        labels = (f"the labels' friction spans {mu.min():g} to {mu.max():g} only (less than "
                  f"{LABEL_SPAN_MIN:g})" if span > 0
                  else f"every label is friction {mu.iloc[0]:g}")
        out.append(f"{labels}: the estimator is fitted to one road, and its prior learned "
                   "from the labels pulls every estimate towards it; on other roads its "
                   "answers are extrapolations (train on logs of several surfaces)")
    return out
