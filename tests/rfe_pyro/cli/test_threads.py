"""The thread choice at a command's entry: no more threads than free cores."""

from __future__ import annotations

import subprocess
import sys

import pytest

from rfe_pyro.cli.threads import choose_threads, cores_busy_elsewhere, set_threads


@pytest.mark.parametrize(("wanted", "busy", "cores", "expect"), [
    (2, 0.0, 2, 2), (2, 0.3, 2, 2), (2, 1.0, 2, 1), (2, 1.9, 2, 1), (2, 5.0, 2, 1),
    (4, 0.4, 4, 4), (4, 2.0, 8, 4), (2, None, 2, 2), (1, 0.0, 2, 1)])
def test_threads_are_what_the_workload_wants_within_the_free_cores(wanted, busy, cores,
                                                                   expect) -> None:
    assert choose_threads(wanted, busy, cores) == expect


def test_a_busy_process_is_seen() -> None:
    burn = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        busy = cores_busy_elsewhere(0.5)
    finally:
        burn.kill()
        burn.wait()
    if busy is None:
        pytest.skip("no /proc/stat on this system")
    assert busy >= 0.5, busy  # the spinning child keeps about one core busy


def test_one_thread_needs_no_look_at_the_machine() -> None:
    import torch

    before = torch.get_num_threads()
    try:
        assert set_threads(1) == 1 and torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
