"""Every notebook runs top to bottom in its small-size mode, and is committed executed."""

from __future__ import annotations

import os
from pathlib import Path

import nbformat
import pytest

NOTEBOOKS = sorted((Path(__file__).parents[1] / "notebooks").glob("*.ipynb"))


def test_there_are_notebooks() -> None:
    assert len(NOTEBOOKS) == 6


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_committed_with_outputs(path: Path) -> None:
    nb = nbformat.read(path, as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code and all(c.get("execution_count") for c in code), (
        f"{path.name} is not executed: run it and commit it with its outputs")
    assert path.stat().st_size < 2_000_000


@pytest.fixture(scope="session")
def dataset_cache(tmp_path_factory) -> Path:
    """One dataset cache for the session's notebooks, shared by pytest-xdist's workers (their
    common base folder), so the small dataset is simulated about once, not six times."""
    base = tmp_path_factory.getbasetemp()
    return (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "datasets"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_runs_in_smoke_mode(path: Path, tmp_path: Path, dataset_cache: Path,
                            monkeypatch) -> None:
    # the time each takes is benchmarks/bench_notebooks.py's to measure, not a test's
    from nbclient import NotebookClient

    from rfe_pyro.notebook import CACHE_ENV

    monkeypatch.setenv("CI", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.setenv("PYTHONWARNINGS", "ignore")
    monkeypatch.setenv(CACHE_ENV, str(dataset_cache))
    nb = nbformat.read(path, as_version=4)
    NotebookClient(nb, timeout=600, kernel_name="python3",
                   resources={"metadata": {"path": str(tmp_path)}}).execute()
    assert any(dataset_cache.glob("dataset-*/meta.json")), "the notebook used no dataset cache"
