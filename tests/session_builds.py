"""The session's shared folders (the small dataset and a run trained on it) and how they are
built: once for all pytest-xdist workers, in a background process started as the first test
runs, so that no worker waits for another's build behind the notebooks.

``python -m tests.session_builds ROOT NAME=FD ...`` is that process: it builds each NAME
under ROOT in order, holding NAME's lock (the open file FD, locked by the worker that
started it) until NAME is whole, so a worker asking for NAME waits for it on the same lock.
"""

from __future__ import annotations

import fcntl
import os
import sys
from collections.abc import Callable
from pathlib import Path

#: every shared folder, in build order (a run needs the dataset), and the pytest fixture
#: whose name a test asks for
FIXTURES = {"small-dataset": "small_dataset", "small-run": "small_run"}


def build_small_dataset(root: Path, out: Path) -> None:
    """`rfe simulate --scale small` (about 12-25 s)."""
    from rfe_pyro.cli import main

    assert main(["simulate", "--out", str(out), "--scale", "small", "--seed", "1",
                 "--quiet"]) == 0


def build_small_run(root: Path, out: Path) -> None:
    """`rfe train --recipe paper` on the small dataset (about 30-55 s)."""
    from rfe_pyro.cli import main

    assert main(["train", "--recipe", "paper", str(root / "small-dataset"), "--out", str(out),
                 "--steps", "2500", "--quiet"]) == 0


BUILDS: dict[str, Callable[[Path, Path], None]] = {
    "small-dataset": build_small_dataset, "small-run": build_small_run}


def lock_path(root: Path, name: str) -> Path:
    return root / f"{name}.fixture-lock"  # not rfe's own .NAME.lock


def built_once(root: Path, name: str) -> Path:
    """The folder ``root/name``, built here unless it is whole already; a file lock makes
    every other process wait while one builds (rfe builds beside and renames, so a folder
    that exists is whole)."""
    target = root / name
    with open(lock_path(root, name), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes, or the process dies
        if not target.exists():
            BUILDS[name](root, target)
    return target


def wanted(fixture_names: list[list[str]]) -> list[str]:
    """The folders the collected tests need, in build order (each test's fixture names are
    its whole closure: a test that asks for the run lists the dataset too)."""
    asked = {n for names in fixture_names for n in names}
    return [name for name, fixture in FIXTURES.items() if fixture in asked]


def _die_with_parent() -> None:
    """Ask Linux to end this process when the worker that started it ends (an interrupted
    session leaves no build running); elsewhere a no-op."""
    import ctypes
    import signal

    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (AttributeError, OSError):
        pass


def main(argv: list[str]) -> int:
    import torch

    _die_with_parent()
    torch.set_num_threads(1)  # as every worker (tests/conftest.py): the same bytes
    root, held = Path(argv[0]), [a.split("=", 1) for a in argv[1:]]
    for name, fd in held:
        try:
            if not (root / name).exists():
                BUILDS[name](root, root / name)
        finally:
            os.close(int(fd))  # the lock goes with the last open copy: the workers go on
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
