"""Shared test set-up: seeded RNGs, a clean Pyro param store, Pyro validation on."""

from __future__ import annotations

import fcntl
import os
from collections.abc import Callable
from pathlib import Path

import pyro
import pytest

DATA = Path(__file__).parent / "data"


def pytest_configure(config: pytest.Config) -> None:
    """One intra-op thread per pytest-xdist worker (the test command's entry): our nets are
    tiny, and two workers with two threads each on two cores run SVI many times slower."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        import torch

        torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _seed_and_clean() -> None:
    pyro.set_rng_seed(0)  # seeds random, numpy and torch
    pyro.clear_param_store()
    pyro.enable_validation(True)


@pytest.fixture(scope="session")
def tire_path() -> Path:
    return DATA / "MagicFormula61_Parameters.tir"


@pytest.fixture(scope="session")
def tire(tire_path: Path):
    from rfe_pyro.physics.tir import read_tir

    return read_tir(tire_path)


@pytest.fixture(scope="session")
def golden():
    import pandas as pd

    return pd.read_csv(DATA / "mfeval_mf61_useMode111.csv")


def _built_once(tmp_path_factory: pytest.TempPathFactory, name: str,
                build: Callable[[Path], None]) -> Path:
    """The folder ``name``, built by ``build`` once in the whole session. pytest-xdist's
    workers share their base folders' parent: the first worker to ask builds there while a
    file lock makes the others wait, so the session's dataset and run cost one worker's
    time, not each worker's. Tests only read these folders (those that write copy them)."""
    base = tmp_path_factory.getbasetemp()
    root = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    target = root / name
    with open(root / f"{name}.fixture-lock", "w") as lock:  # not rfe's own .NAME.lock
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes, or the worker dies
        if not target.exists():  # rfe builds beside and renames: a folder here is whole
            build(target)
    return target


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`rfe simulate --scale small` once per test session (about 25 s)."""
    from rfe_pyro.cli import main

    def build(out: Path) -> None:
        assert main(["simulate", "--out", str(out), "--scale", "small", "--seed", "1",
                     "--quiet"]) == 0

    return _built_once(tmp_path_factory, "small-dataset", build)


@pytest.fixture(scope="session")
def small_run(small_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`rfe train` on the small dataset, once per session (about 55 s)."""
    from rfe_pyro.cli import main

    def build(out: Path) -> None:
        assert main(["train", "--recipe", "paper", str(small_dataset), "--out", str(out),
                     "--steps", "2500", "--quiet"]) == 0

    return _built_once(tmp_path_factory, "small-run", build)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The notebooks first: each is a long item (a kernel running a whole notebook), and at
    the end of the queue they left one pytest-xdist worker idle while the other finished
    them; first, the short tests fill the end. The order is otherwise as collected."""
    items.sort(key=lambda item: 0 if item.nodeid.startswith("tests/test_notebooks.py::"
                                                            "test_runs_in_smoke_mode") else 1)
