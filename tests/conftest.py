"""Shared test set-up: seeded RNGs, a clean Pyro param store, Pyro validation on."""

from __future__ import annotations

import fcntl
import os
import subprocess
import sys
from pathlib import Path

import pyro
import pytest

from tests import session_builds as builds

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


def _shared_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The folder every process of this session shares: pytest-xdist's workers' base folders
    have one parent."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


@pytest.fixture(scope="session", autouse=True)
def _session_builds_in_the_background(request: pytest.FixtureRequest,
                                      tmp_path_factory: pytest.TempPathFactory):
    """One process of the session (the first worker, or pytest itself without xdist) starts
    building the shared folders the collected tests need, in a background process, as its
    first test starts: the notebooks run first and need none, so the build is done, or
    nearly, when the first test asks. Each folder's lock is taken here, without waiting,
    and handed to that process; a folder whose lock another process holds is left to it."""
    if os.environ.get("PYTEST_XDIST_WORKER", "gw0") != "gw0":
        yield
        return
    root = _shared_root(tmp_path_factory)
    names = [n for n in builds.wanted([item.fixturenames for item in request.session.items])
             if not (root / n).exists()]
    held = []
    for name in names:
        f = open(builds.lock_path(root, name), "w")  # noqa: SIM115 (handed to the process)
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.close()
            break  # another process builds it (and so what follows it)
        held.append((name, f))
    proc = None
    if held:
        args = [f"{name}={f.fileno()}" for name, f in held]
        with open(root / "session-builds.log", "w") as log:
            proc = subprocess.Popen([sys.executable, "-m", "tests.session_builds", str(root),
                                     *args], cwd=Path(__file__).parents[1], stdout=log,
                                    stderr=subprocess.STDOUT,
                                    pass_fds=[f.fileno() for _, f in held])
        for _, f in held:
            f.close()  # the process holds the locks now
    yield
    if proc is not None:
        proc.wait()  # other workers may still be waiting for its folders


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`rfe simulate --scale small`, once per test session (tests/session_builds.py)."""
    return builds.built_once(_shared_root(tmp_path_factory), "small-dataset")


@pytest.fixture(scope="session")
def small_run(small_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`rfe train --recipe paper` on the small dataset, once per session; tests only read
    these folders (those that write copy them)."""
    return builds.built_once(_shared_root(tmp_path_factory), "small-run")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The notebooks first: each is a long item (a kernel running a whole notebook), and at
    the end of the queue they left one pytest-xdist worker idle while the other finished
    them; first, the short tests fill the end. The order is otherwise as collected."""
    items.sort(key=lambda item: 0 if item.nodeid.startswith("tests/test_notebooks.py::"
                                                            "test_runs_in_smoke_mode") else 1)
