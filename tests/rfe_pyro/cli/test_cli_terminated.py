"""SIGTERM (timeout, kill, a CI's cancel) stops a command as Ctrl-C does: what it was
building is removed, what was there before stays, and it says so with exit 143."""

from __future__ import annotations

import hashlib
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

_RFE = [sys.executable, "-c", "import sys; from rfe_pyro.cli import main; sys.exit(main())"]


def _digests(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in folder.iterdir()}


def test_sigterm_mid_simulation_leaves_the_old_dataset_and_no_half_built_one(
        small_dataset: Path, tmp_path: Path) -> None:
    old = tmp_path / "data"
    shutil.copytree(small_dataset, old)
    before = _digests(old)
    p = subprocess.Popen([*_RFE, "simulate", "--scale", "small", "--seed", "3", "--out",
                          str(old), "--force", "--quiet"], cwd=tmp_path,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while not list(tmp_path.glob(".data.building-*")):
            assert p.poll() is None, p.communicate()
            assert time.monotonic() < deadline, "no folder being built after 120 s"
            time.sleep(0.1)
        time.sleep(2.0)  # into the simulation
        assert p.poll() is None, "the simulation ended before it could be stopped"
        os.kill(p.pid, signal.SIGTERM)  # the command alone, as timeout and kill send it
        _, err = p.communicate(timeout=120)
    finally:  # a failed check leaves no simulation running behind the suite
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert p.returncode == 143, err.decode()
    assert "terminated (SIGTERM): rfe simulate stopped; nothing was replaced" in err.decode()
    # the check can fail: Python's default for SIGTERM left .data.building-* (and .data.lock)
    assert sorted(q.name for q in tmp_path.iterdir()) == ["data"]
    assert _digests(old) == before
