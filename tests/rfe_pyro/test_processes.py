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

from rfe_pyro.processes import from_bytes, spawn_pool, to_bytes

_SCRIPT = r"""
import sys
import time
from concurrent.futures import ProcessPoolExecutor
import multiprocessing as mp
from rfe_pyro.processes import spawn_pool
from tests.rfe_pyro.test_processes import busy, busy_bar, busy_pid

def plain(n):
    return ProcessPoolExecutor(n, mp_context=mp.get_context("spawn"))

if __name__ == "__main__":
    kind = sys.argv[1]
    if kind in ("killed", "killed plain"):  # the parent killed outright mid-task
        import os, signal
        with (spawn_pool(1) if kind == "killed" else plain(1)) as p:
            print(p.submit(busy_pid, 0.0).result(), flush=True)  # the worker's id, started
            p.submit(busy, 60.0)
            time.sleep(0.5)
            os.kill(os.getpid(), signal.SIGKILL)
    pool = {"spawn_pool": spawn_pool, "plain": plain,
            "bars": lambda n: spawn_pool(n, lines=2), "bars unpassed": spawn_pool}[kind]
    try:
        with pool(2) as p:
            # both workers started (two tasks side by side in two processes), then one busy
            # and one idle, as when one refit start finishes before the other
            while len({f.result() for f in [p.submit(busy_pid, 1.0) for _ in range(2)]}) < 2:
                pass
            long = p.submit(busy_bar, 60.0, 1 if kind.startswith("bars") else None)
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


def busy_bar(seconds: float, position: int | None = None) -> None:
    """Work behind a progress bar, as the refit's starts and the L2 baseline's fit: shown at
    ``position`` on stderr (as the second of two refit starts), hidden without one."""
    from tqdm.auto import tqdm

    # its lock made at once, even when not shown
    for _ in tqdm(range(1), desc="start 2", disable=position is None, position=position):
        busy(seconds)


def busy_pid(seconds: float) -> int:
    busy(seconds)
    return os.getpid()


def total(sent) -> float:
    """A worker's sum of a tensor, sent as it is or as bytes."""
    return float((from_bytes(sent) if isinstance(sent, bytes) else sent).sum())


def _screen(stream: str) -> list[str]:
    """The rows a terminal shows for ``stream``: tqdm's carriage returns, newlines and
    cursor-up escapes applied, each character written where the cursor is."""
    rows, r, c, i = [[]], 0, 0, 0
    while i < len(stream):
        if stream.startswith("\x1b[A", i):
            r, i = max(r - 1, 0), i + 3
            continue
        ch, i = stream[i], i + 1
        if ch == "\n":
            r, c = r + 1, 0
        elif ch == "\r":
            c = 0
        else:
            while len(rows) <= r:
                rows.append([])
            rows[r].extend(" " * (c + 1 - len(rows[r])))
            rows[r][c], c = ch, c + 1
        while len(rows) <= r:
            rows.append([])
    return ["".join(row).rstrip() for row in rows]


def _interrupted(pool: str) -> str:
    """stderr of the script with ``pool`` sent SIGINT to its process group mid-work."""
    root = Path(__file__).resolve().parents[2]
    # bytes, decoded here: text mode would turn tqdm's carriage returns into newlines
    p = subprocess.Popen([sys.executable, "-c", _SCRIPT, pool], cwd=root,
                         start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert p.stdout.readline() == b"ready\n"
    time.sleep(1.0)  # the long task taken up
    os.killpg(p.pid, signal.SIGINT)
    _, raw = p.communicate(timeout=60)
    err = raw.decode()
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


def test_ctrl_c_under_the_workers_bars_gives_the_message_a_line_of_its_own() -> None:
    rows = _screen(_interrupted("bars"))
    assert rows[-2:] == ["interrupted []", ""], rows  # a row of its own, below the bar
    assert any(row.startswith("start 2:") for row in rows[:-2]), rows  # the bar kept
    # the check can fail: without the pool knowing of the bars, the message runs on
    # from the first bar's line
    rows = _screen(_interrupted("bars unpassed"))
    assert "interrupted []" not in rows, rows


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def _worker_after_killed_parent(kind: str) -> bool:
    """Whether the script's worker still lives 5 s after its parent was SIGKILLed mid-task
    (the worker is stopped here either way)."""
    root = Path(__file__).resolve().parents[2]
    p = subprocess.Popen([sys.executable, "-c", _SCRIPT, kind], cwd=root,
                         start_new_session=True, stdout=subprocess.PIPE,
                         stderr=subprocess.DEVNULL)
    with p.stdout:
        worker = int(p.stdout.readline())
    p.wait(timeout=60)
    try:
        deadline = time.monotonic() + 5.0
        while _alive(worker) and time.monotonic() < deadline:
            time.sleep(0.1)
        return _alive(worker)
    finally:
        if _alive(worker):
            os.kill(worker, signal.SIGKILL)


def test_a_worker_ends_once_its_parent_is_killed_outright() -> None:
    # SIGKILL (the OOM killer, a CI runner's hard cancel) gives the parent no chance to stop
    # its workers: one from a killed rfe reference had run on for an hour (stop 57)
    assert not _worker_after_killed_parent("killed")
    # the check can fail: a plain pool's worker goes on with its task
    assert _worker_after_killed_parent("killed plain")


def test_a_tensor_sent_as_bytes_stays_where_it_is_and_arrives_whole() -> None:
    # the pool's own pickling moves a tensor's storage into shared memory in place, in its
    # feeder thread, while the caller may read it (a fit beside the L2 baseline read freed
    # memory); to_bytes copies it here and leaves it alone
    import torch

    sent, plain = torch.arange(1000.0), torch.arange(1000.0)
    where = sent.untyped_storage().data_ptr()
    with spawn_pool(1) as pool:
        assert pool.submit(total, to_bytes(sent)).result() == float(sent.sum())
        assert pool.submit(total, plain).result() == float(plain.sum())
    assert not sent.is_shared() and sent.untyped_storage().data_ptr() == where
    assert plain.is_shared()  # why: what to_bytes keeps the callers' tensors from
