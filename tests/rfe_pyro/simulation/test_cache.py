"""The dataset cache: what it returns is what the simulator returns, it simulates each
configuration once, its key follows everything that decides the bytes, and it refuses a
folder it cannot write."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import pandas as pd
import pytest

from rfe_pyro.data.outputs import OutputError
from rfe_pyro.simulation import cache as C
from rfe_pyro.simulation.dataset import SimConfig, simulate_dataset

# two short runs at the lowest rate: about 4 s
CFG = SimConfig(seed=5, rate=10.0, split_counts={"train": {"HSW": 1}, "test": {"BC": 1}})


def test_the_cache_returns_the_simulators_dataset_and_simulates_it_once(
        tmp_path: Path, monkeypatch) -> None:
    train, test, meta = simulate_dataset(CFG, progress=False)
    first = C.cached_dataset(CFG, tmp_path / "cache")
    (folder,) = (tmp_path / "cache").glob("dataset-*")
    assert folder.name == f"dataset-{C.dataset_key(CFG)}"

    def no_simulation(*args, **kwargs):
        raise AssertionError("simulated again")

    monkeypatch.setattr(C, "simulate_dataset", no_simulation)
    again = C.cached_dataset(CFG, tmp_path / "cache")
    for got in (first, again):
        pd.testing.assert_frame_equal(got[0], train)
        pd.testing.assert_frame_equal(got[1], test)
        assert got[2] == json.loads(json.dumps(meta))
    with pytest.raises(AssertionError, match="simulated again"):  # another config misses
        C.cached_dataset(dataclasses.replace(CFG, seed=6), tmp_path / "cache")


def test_without_a_cache_nothing_is_written(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    train, _, _ = C.cached_dataset(CFG, None)
    assert len(train) and not any(tmp_path.iterdir())


def test_the_key_follows_the_config_the_tire_files_bytes_and_the_source(
        tmp_path: Path, tire_path: Path, monkeypatch) -> None:
    key = C.dataset_key(CFG)
    assert C.dataset_key(dataclasses.replace(CFG)) == key
    assert C.dataset_key(dataclasses.replace(CFG, seed=6)) != key
    tir = tmp_path / "copy.tir"
    shutil.copyfile(tire_path, tir)
    copy = dataclasses.replace(CFG, tire_front=str(tir))
    assert C.dataset_key(copy) != key  # the path is in meta.json
    before = C.dataset_key(copy)
    tir.write_text(tire_path.read_text() + "$ a comment: the same values, other bytes\n")
    assert C.dataset_key(copy) != before
    monkeypatch.setattr(C, "_source_digest", lambda: "edited")
    assert C.dataset_key(CFG) != key


def test_a_cache_that_cannot_be_written_is_refused_by_name(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(OutputError, match=r"file/cache: cannot be the dataset cache"):
        C.cached_dataset(CFG, blocker / "cache")
