"""How many intra-op threads a command's workload gets, chosen at its entry.

Batched read-outs gain from both cores on an idle machine, but with torch's threads
competing against another busy process each thread waits for the slowest: `rfe evaluate`
on the demo run takes 29 s with 2 threads and 46 s with 1 on an idle 2-core machine, and
200 s with 2 against 45 s with 1 beside one busy process. So a command asks for what its
workload gains from and gets no more threads than the cores other processes leave free.
"""

from __future__ import annotations

import os
import time

__all__ = ["cores_busy_elsewhere", "choose_threads", "free_cores", "set_threads"]

#: how long the machine's load is watched before choosing (seconds)
WINDOW_S = 0.25


def _cpu_jiffies() -> tuple[int, int] | None:
    """(busy, total) jiffies over all cores from /proc/stat, or None where there is none."""
    try:
        with open("/proc/stat") as f:
            fields = [int(v) for v in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
    return sum(fields[:8]) - idle, sum(fields[:8])


def _own_ticks() -> int:
    """CPU clock ticks this process has used (user + system)."""
    t = os.times()
    return round((t.user + t.system) * os.sysconf("SC_CLK_TCK"))


def cores_busy_elsewhere(window_s: float = WINDOW_S) -> float | None:
    """Cores that other processes kept busy over the last ``window_s`` seconds (Linux
    /proc/stat), or None where that cannot be read."""
    a, own_a = _cpu_jiffies(), _own_ticks()
    if a is None:
        return None
    time.sleep(window_s)
    b, own_b = _cpu_jiffies(), _own_ticks()
    if b is None or b[1] <= a[1]:
        return None
    cores = os.cpu_count() or 1
    others = (b[0] - a[0]) - (own_b - own_a)
    return max(0.0, cores * others / (b[1] - a[1]))


def choose_threads(wanted: int, busy_elsewhere: float | None, cores: int | None = None,
                   ) -> int:
    """``wanted`` threads, at most the cores left free (rounded), at least one."""
    if busy_elsewhere is None:
        return max(1, wanted)
    free = (cores or os.cpu_count() or 1) - busy_elsewhere
    return max(1, min(wanted, int(free + 0.5)))


def free_cores() -> int:
    """The cores other processes leave free (at least one): how many processes a command
    may run side by side."""
    return choose_threads(os.cpu_count() or 1, cores_busy_elsewhere())


def set_threads(wanted: int) -> int:
    """Set torch's intra-op threads for this command (at its entry, never at import):
    one needs no look at the machine; more are granted as far as cores are free."""
    import torch

    n = 1 if wanted <= 1 else choose_threads(wanted, cores_busy_elsewhere())
    torch.set_num_threads(n)
    return n
