"""A table's rows as tensors: the maneuver names become codes that subsets keep."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch

from rfe_pyro.data.tensors import TireData, frame_tensors


def _table(maneuver: list | None) -> pd.DataFrame:
    n = 4
    df = pd.DataFrame({"kappa": [0.01] * n, "alpha": [0.0] * n, "Fz": [4000.0] * n,
                       "Fx": [100.0] * n, "Fy": [0.0] * n, "mu": [0.5] * n,
                       "run_id": [0, 0, 1, 2]})
    if maneuver is not None:
        df["maneuver"] = maneuver
    return df


def test_maneuver_names_become_sorted_codes_and_missing_ones_minus_one() -> None:
    d = TireData.from_frame(_table(["SS", " B/A ", None, ""]))
    assert d.maneuver.tolist() == [1, 0, -1, -1]
    assert d.subset(torch.tensor([1, 0])).maneuver.tolist() == [0, 1]
    assert TireData.from_frame(_table(None)).maneuver is None
    assert TireData.from_frame(_table(None)).subset(torch.tensor([0])).maneuver is None


def test_maneuver_must_have_a_code_per_row() -> None:
    d = TireData.from_frame(_table(["a", "b", "a", "b"]))
    with pytest.raises(ValueError, match="maneuver must be"):
        TireData(d.inputs, d.obs, d.mu, d.run_id, d.observe, torch.zeros(3, dtype=torch.long))


def test_a_table_of_one_run_is_refused_for_validation_by_what_it_lacks() -> None:
    table = _table(None)
    train, val = TireData.from_frame(table).split_runs(0.4)
    assert len(val.run_id) and not set(val.run_id.tolist()) & set(train.run_id.tolist())
    with pytest.raises(ValueError, match="the table has no run_id column: give each"):
        TireData.from_frame(table.drop(columns="run_id")).split_runs(0.2)
    with pytest.raises(ValueError, match=r"the table holds one run \(run_id 7\)"):
        TireData.from_frame(table.assign(run_id=7)).split_runs(0.2)


def test_run_ids_stay_as_numbers_and_names_become_codes_in_order_of_appearance() -> None:
    # a logger names its runs ("2026-05-01 run 3"); the tensors only tell runs apart, and
    # integer ids keep their values (the training splits' bytes)
    assert TireData.from_frame(_table(None)).run_id.tolist() == [0, 0, 1, 2]
    named = _table(None).assign(run_id=["b run", "b run", "a run", "c"])
    assert TireData.from_frame(named).run_id.tolist() == [0, 0, 1, 2]
    spaced = _table(None).assign(run_id=[7, 7, 3, 9])
    assert TireData.from_frame(spaced).run_id.tolist() == [7, 7, 3, 9]


def test_the_tensors_keep_the_layout_that_a_runs_bytes_depend_on() -> None:
    # column-major, as a frame's selection of several columns gives it: a row-major input
    # (np.column_stack) gave the networks' kernels other roundings and a notebook's run
    # other bytes (model.pt a906fd50 -> 64be175d)
    df = pd.DataFrame({"kappa": [0.01, 0.02, 0.03], "alpha": [0.0, 0.01, 0.02],
                       "Fz": [4000, 4100, 4200], "Fx": [10.0, 20.0, 30.0],
                       "Fy": [1.0, 2.0, 3.0]})  # an integer load: a second block
    inputs, obs = frame_tensors(df, ("Fx", "Fy"))
    want = torch.tensor(df[["kappa", "alpha", "Fz"]].to_numpy(np.float64), dtype=torch.float32)
    assert torch.equal(inputs, want) and inputs.stride() == want.stride() == (1, 3)
    assert obs.stride() == (1, 3)
    data = TireData.from_frame(df)
    assert data.inputs.stride() == (1, 3) and torch.equal(data.obs, obs)
