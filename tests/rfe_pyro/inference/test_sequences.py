"""sequences: a log's rows per filtered sequence, as pandas' groupby finds them."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from rfe_pyro.inference.estimate import alike_names, sequences


def _groupby(df: pd.DataFrame, by: tuple[str, ...]) -> dict[tuple, np.ndarray]:
    keys = [c for c in by if c in df.columns]
    found = df.groupby(keys, sort=False).indices
    return {k if isinstance(k, tuple) else (k,): idx for k, idx in found.items()}


def _frame(rng: np.random.Generator, n: int, run_type: str, wheel_type: str) -> pd.DataFrame:
    run = rng.integers(0, 4, n)
    df = pd.DataFrame({
        "run_id": ([f"2026-05-0{r} run" for r in run] if run_type == "name"
                   else run.astype(run_type)),
        "wheel": pd.array(rng.choice(["FL", "FR", "RL", "RR"], n), dtype=wheel_type),
    })
    if n > 3:  # a missing name in each column: in no sequence
        df.loc[int(rng.integers(0, n)), "wheel"] = None
        if run_type in ("float64", "name"):
            df.loc[int(rng.integers(0, n)), "run_id"] = None
    return df


@pytest.mark.parametrize("run_type", ["int32", "int64", "float64", "name"])
@pytest.mark.parametrize("wheel_type", ["string", "object", "category"])
def test_the_sequences_are_groupbys_in_order_of_first_appearance(run_type: str,
                                                                 wheel_type: str) -> None:
    rng = np.random.default_rng(7)
    for n in (0, 1, 4, 37, 500):
        df = _frame(rng, n, run_type, wheel_type)
        for by in (("run_id", "wheel"), ("run_id",), ("wheel",), ("run_id", "lane")):
            keys, got = sequences(df, by)
            want = _groupby(df, by)
            assert keys == [c for c in by if c in df.columns]
            assert list(got) == list(want)  # the keys and their order
            for k in want:
                assert np.array_equal(got[k], want[k]) and got[k].dtype == want[k].dtype


def test_without_key_columns_every_row_is_one_sequence() -> None:
    keys, got = sequences(pd.DataFrame({"t": [0.0, 0.01, 0.02]}), ("run_id", "wheel"))
    assert keys == [] and list(got) == [()] and np.array_equal(got[()], [0, 1, 2])


def test_a_row_missing_a_key_is_in_no_sequence() -> None:
    df = pd.DataFrame({"run_id": [1, 1, 1], "wheel": ["FL", None, "FL"]})
    _, got = sequences(df, ("run_id", "wheel"))
    assert list(got) == [(1, "FL")] and np.array_equal(got[(1, "FL")], [0, 2])


def test_names_alike_but_for_case_or_spaces_are_found_within_their_other_keys() -> None:
    df = pd.DataFrame({"run_id": np.array([1, 1, 1, 1, 2, 2], dtype=np.int32),
                       "wheel": ["FL", "FR", " fl", "FR", "fl", "RR"]})
    keys, groups = sequences(df, ("run_id", "wheel"))
    found = alike_names(dict.fromkeys(groups, tuple(keys)))
    # run 1's 'FL' and ' fl' are one wheel written two ways; run 2's 'fl' is its own run's
    assert found == [{"run_id": [1], "wheel": [" fl", "FL"]}]
    assert type(found[0]["run_id"][0]) is int  # numpy's scalars as Python's, for JSON
    clean = df.assign(wheel=["FL", "FR", "FL", "FR", "fl", "RR"])
    keys, groups = sequences(clean, ("run_id", "wheel"))
    assert alike_names(dict.fromkeys(groups, tuple(keys))) == []
    named = pd.DataFrame({"run_id": ["Run A", "run a", "Run B"]})
    keys, groups = sequences(named, ("run_id",))
    assert alike_names(dict.fromkeys(groups, tuple(keys))) == [{"run_id": ["Run A", "run a"]}]
