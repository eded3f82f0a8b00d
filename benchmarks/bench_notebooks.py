"""Each notebook's time in its small-size mode (as `make test` runs it), and its slowest cells.

The notebooks share one dataset cache (``$RFE_PYRO_CACHE``, a fresh folder here unless
``--cache`` names one), as in the tests: the first notebook simulates the small dataset, the
others read it. Run alone for a timing; the notebooks run one after another.

Run: .venv/bin/python benchmarks/bench_notebooks.py [NAME ...] [--cache DIR] [--cells N]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from datetime import datetime
from pathlib import Path

import nbformat
from nbclient import NotebookClient

from rfe_pyro.notebook import CACHE_ENV

NOTEBOOKS = Path(__file__).parents[1] / "notebooks"


def _seconds(cell) -> float | None:
    t = cell.metadata.get("execution", {})
    a, b = t.get("iopub.execute_input"), t.get("shell.execute_reply")
    if not (a and b):
        return None
    return (datetime.fromisoformat(b) - datetime.fromisoformat(a)).total_seconds()


def run_notebook(path: Path, workdir: Path) -> tuple[float, list[tuple[float, int, str]]]:
    """Wall seconds of the whole notebook and (seconds, index, first line) of each cell."""
    nb = nbformat.read(path, as_version=4)
    t0 = time.perf_counter()
    NotebookClient(nb, timeout=900, kernel_name="python3",
                   resources={"metadata": {"path": str(workdir)}}).execute()
    wall = time.perf_counter() - t0
    cells = [(s, i, (c.source.splitlines() or [""])[0][:60]) for i, c in enumerate(nb.cells)
             if c.cell_type == "code" and (s := _seconds(c)) is not None]
    return wall, cells


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("names", nargs="*", help="notebook stems (default: all)")
    ap.add_argument("--cache", type=Path, help="the dataset cache (default: a fresh folder)")
    ap.add_argument("--cells", type=int, default=3, help="slowest cells shown per notebook")
    args = ap.parse_args()
    paths = sorted(NOTEBOOKS.glob("*.ipynb"))
    if args.names:
        paths = [p for p in paths if p.stem in args.names]
        missing = set(args.names) - {p.stem for p in paths}
        if missing:
            ap.error(f"no such notebook: {sorted(missing)}")
    os.environ.update({"CI": "1", "MPLBACKEND": "Agg", "PYTHONWARNINGS": "ignore"})
    with tempfile.TemporaryDirectory() as tmp:
        os.environ[CACHE_ENV] = str(args.cache or Path(tmp) / "datasets")
        print(f"{'notebook':<34} {'seconds':>8}  slowest cells (seconds, index, first line)")
        total = 0.0
        for path in paths:
            work = Path(tmp) / path.stem
            work.mkdir()
            wall, cells = run_notebook(path, work)
            total += wall
            slow = "; ".join(f"{s:.1f} [{i}] {line}" for s, i, line in
                             sorted(cells, reverse=True)[:args.cells])
            print(f"{path.stem:<34} {wall:8.1f}  {slow}", flush=True)
        print(f"{'all, one after another':<34} {total:8.1f}")


if __name__ == "__main__":
    main()
