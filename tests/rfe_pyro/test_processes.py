"""Spawned pools stop with their parent: Ctrl-C, which the terminal sends to the whole process
group, gives the parent's one line and no worker's traceback (nor the resource tracker's
warning of a semaphore a terminated worker held), and an error leaving the block stops the
workers mid-task instead of waiting for them."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import subprocess
import sys
import time
from concurrent.futures import BrokenExecutor, CancelledError
from pathlib import Path

import pytest

from rfe_pyro.processes import spawn_pool

_SCRIPT = r"""
import sys
from concurrent.futures import ProcessPoolExecutor
import multiprocessing as mp
from rfe_pyro.processes import spawn_pool
from tests.rfe_pyro.test_processes import busy_bar, busy_pid

def plain(n):
    return ProcessPoolExecutor(n, mp_context=mp.get_context("spawn"))

if __name__ == "__main__":
    pool = spawn_pool if sys.argv[1] == "spawn_pool" else plain
    try:
        with pool(2) as p:
            # both workers started (two tasks side by side in two processes), then one busy
            # and one idle, as when one refit start finishes before the other
            while len({f.result() for f in [p.submit(busy_pid, 1.0) for _ in range(2)]}) < 2:
                pass
            long = p.submit(busy_bar, 60.0)
            print("ready", flush=True)
            long.result()
    except KeyboardInterrupt:
        print("interrupted", mp.active_children(), file=sys.stderr)
        sys.exit(130)
"""


def busy(seconds: float) -> float:
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        sum(range(1000))
    return seconds


def busy_bar(seconds: float) -> None:
    """Work behind a progress bar, as the refit's starts and the L2 baseline's fit."""
    from tqdm.auto import tqdm

    for _ in tqdm(range(1), disable=True):  # its lock made at once, even when not shown
        busy(seconds)


def busy_pid(seconds: float) -> int:
    busy(seconds)
    return os.getpid()


def _interrupted(pool: str) -> str:
    """stderr of the script with ``pool`` sent SIGINT to its process group mid-work."""
    root = Path(__file__).resolve().parents[2]
    p = subprocess.Popen([sys.executable, "-c", _SCRIPT, pool], cwd=root, text=True,
                         start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert p.stdout.readline() == "ready\n"
    time.sleep(1.0)  # the long task taken up
    os.killpg(p.pid, signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    return err


def test_ctrl_c_gives_the_parents_line_and_no_workers_traceback() -> None:
    assert _interrupted("spawn_pool") == "interrupted []\n"
    # the check can fail: a plain pool's idle worker dies of the interrupt, printing it
    assert "Traceback" in _interrupted("plain")


def test_an_error_leaving_the_block_stops_the_workers_mid_task() -> None:
    with pytest.raises(RuntimeError, match="the fit failed"):
        with spawn_pool(1) as pool:
            job = pool.submit(busy, 60.0)
            raise RuntimeError("the fit failed")
    assert mp.active_children() == []
    with pytest.raises((BrokenExecutor, CancelledError)):  # stopped, not waited for
        job.result(timeout=0)
