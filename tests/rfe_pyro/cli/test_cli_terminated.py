"""SIGTERM (timeout, kill, a CI's cancel) stops a command as Ctrl-C does: what it was
building is removed and it says so with exit 143."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

_RFE = [sys.executable, "-c", "import sys; from rfe_pyro.cli import main; sys.exit(main())"]


def test_sigterm_mid_demo_leaves_no_half_built_folder(tmp_path: Path) -> None:
    # rfe demo builds its folder from its first step to its last (a command that builds
    # only while it writes, as rfe simulate does, leaves too short a window to hit)
    work, tmp = tmp_path / "work", tmp_path / "tmp"
    work.mkdir()
    tmp.mkdir()
    p = subprocess.Popen([*_RFE, "demo", "--out", str(work / "demo")], cwd=work,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         env={**os.environ, "TMPDIR": str(tmp)})  # its temporary folders
    try:
        deadline = time.monotonic() + 120
        while not list(work.glob(".demo.building-*")):
            assert p.poll() is None, p.communicate()
            assert time.monotonic() < deadline, "no folder being built after 120 s"
            time.sleep(0.1)
        time.sleep(3.0)  # into its first step, the simulation (about 20 s)
        assert p.poll() is None, "the demo ended before it could be stopped"
        os.kill(p.pid, signal.SIGTERM)  # the command alone, as timeout and kill send it
        _, err = p.communicate(timeout=120)
    finally:  # a failed check leaves no demo running behind the suite
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert p.returncode == 143, err.decode()
    assert "terminated (SIGTERM): rfe simulate stopped; nothing was replaced" in err.decode()
    # the check can fail: Python's default for SIGTERM left .demo.building-* and .demo.lock
    assert list(work.iterdir()) == [] and list(tmp.iterdir()) == []
