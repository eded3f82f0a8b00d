"""training_warnings: a table appended to itself and labels of one road are warned of, and a
table of distinct rows over several roads is not."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from rfe_pyro.data.training_checks import (
    LABEL_SPAN_MIN,
    REPEATED_WARN_SHARE,
    training_warnings,
)

OBSERVE = ("Fx", "Fy")


@pytest.fixture
def train(small_dataset: Path) -> pd.DataFrame:
    return pd.read_parquet(small_dataset / "train.parquet")


def test_a_simulated_table_has_no_warning(train: pd.DataFrame) -> None:
    assert training_warnings(train, OBSERVE) == []


def test_repeated_rows_warn_from_their_share(train: pd.DataFrame) -> None:
    (line,) = training_warnings(pd.concat([train, train]), OBSERVE)
    assert line.startswith(f"{len(train):,} rows (50.0 %) repeat an earlier row exactly")
    few = int(REPEATED_WARN_SHARE * len(train)) - 1
    assert training_warnings(pd.concat([train, train.head(few)]), OBSERVE) == []
    # the same values at another time are another sample (a standstill's zeros)
    later = train.head(1000).assign(t=train["t"].head(1000) + 1e3)
    assert training_warnings(pd.concat([train, later]), OBSERVE) == []


def test_labels_of_one_road_warn_and_of_several_do_not(train: pd.DataFrame) -> None:
    (line,) = training_warnings(train.assign(mu=0.8), OBSERVE)
    assert line.startswith("every label is friction 0.8: the estimator is fitted to one road")
    near = train.assign(mu=0.8 + (LABEL_SPAN_MIN / 2) * (train.index % 2))
    (line,) = training_warnings(near, OBSERVE)
    assert "spans 0.8 to 0.85 only" in line
    wide = train.assign(mu=0.8 + LABEL_SPAN_MIN * (train.index % 2))
    assert training_warnings(wide, OBSERVE) == []
    # rows without mu are unlabelled rows: the labels judged are the others'
    labelled = (train["run_id"] % 2 == 1).to_numpy()
    one_road = train.assign(mu=[0.8 if keep else float("nan") for keep in labelled])
    (line,) = training_warnings(one_road, OBSERVE)
    assert line.startswith("every label is friction 0.8: ")
    assert training_warnings(wide.assign(mu=wide["mu"].where(labelled)), OBSERVE) == []


def test_rfe_train_says_so_before_it_trains(train: pd.DataFrame, tmp_path: Path,
                                            capsys) -> None:
    from rfe_pyro.cli import main

    src = tmp_path / "twice.parquet"
    pd.concat([train, train]).to_parquet(src)
    assert main(["train", str(src), "--out", str(tmp_path / "run"), "--steps", "2",
                 "--guide-steps", "2", "--no-baseline", "--quiet"]) == 0
    err = capsys.readouterr().err.splitlines()
    assert err[0].startswith("warning: ") and "repeat an earlier row exactly" in err[0]
