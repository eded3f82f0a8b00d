"""TrainingRows: a run's training rows are recognized as read back in the ways a user
stores them, and rows of other maneuvers, or changed past rounding, are not."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from rfe_pyro.data.row_keys import TrainingRows

COLS = ("kappa", "alpha", "Fz", "Fx", "Fy")


@pytest.fixture
def split(small_dataset: Path) -> tuple[pd.DataFrame, pd.DataFrame]:
    return (pd.read_parquet(small_dataset / "train.parquet"),
            pd.read_parquet(small_dataset / "test.parquet"))


def _csv(df: pd.DataFrame, fmt: str | None) -> pd.DataFrame:
    buf = io.StringIO()
    df.to_csv(buf, index=False, float_format=fmt)
    buf.seek(0)
    return pd.read_csv(buf)


def test_training_rows_are_found_as_stored_and_other_maneuvers_are_not(split) -> None:
    train, test = split
    rows = TrainingRows.of_frame(train, COLS)
    part = train.sample(500, random_state=0)
    assert rows.of(part).all() and rows.of(_csv(part, "%g")).all()  # C's six digits
    assert rows.of(part[list(COLS)].astype(np.float32)).all()
    degrees = part.assign(alpha=np.radians(np.degrees(part["alpha"])))
    assert rows.of(degrees).all()
    assert not rows.of(test).any()  # other maneuvers of the same simulation


def test_a_value_changed_past_rounding_is_another_row(split) -> None:
    train, _ = split
    rows = TrainingRows.of_frame(train, COLS)
    part = train.sample(500, random_state=1)
    assert not rows.of(part.assign(Fz=part["Fz"] + 1.0)).any()  # a newton more load
    assert not rows.of(part.assign(Fx=-part["Fx"])).any()
    assert rows.of(_csv(part, "%.3g")).mean() < 0.2  # three digits: mostly other values
    nan = part.assign(Fy=np.nan)
    assert not rows.of(nan).any()


def test_rows_survive_a_trip_to_a_worker_and_bad_shapes_are_refused(split) -> None:
    import pickle

    train, _ = split
    rows = pickle.loads(pickle.dumps(TrainingRows.of_frame(train, COLS)))
    assert rows.of(train.head(50)).all()
    empty = TrainingRows.of_frame(train.head(0), COLS)
    assert not empty.of(train.head(5)).any()
    with pytest.raises(ValueError, match="a column per name"):
        TrainingRows(np.zeros((3, 2)), COLS, np.ones(5))
    with pytest.raises(ValueError, match="positive"):
        TrainingRows(np.zeros((3, 5)), COLS, np.zeros(5))
