"""Work spread over spawned processes: modules and tensors sent as bytes, one pool context.

A spawned worker starts a fresh interpreter, so what it runs must be importable by name: a
module whose class is defined in a notebook's ``__main__`` cannot be rebuilt there, and the
caller runs such work in its own process instead (:func:`spawnable`). Workers are spawned,
never forked: a forked child inherits torch's thread pools mid-state.
"""

from __future__ import annotations

import io
import multiprocessing as mp
import os
import pickle
import signal
import sys
import time
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager

import torch
from torch import nn

__all__ = ["to_bytes", "from_bytes", "spawnable", "spawn_pool"]


def to_bytes(obj: object) -> bytes:
    """``obj`` (modules, tensors, data holding them, or a tuple of these) as bytes for a
    spawned worker, copied here and now.

    Whatever holds a tensor goes to a pool this way: the pool's own pickling (torch's
    reductions) moves a tensor's storage into shared memory in place, in the pool's feeder
    thread, after ``submit`` has returned. A caller reading that tensor meanwhile (the fit
    beside the L2 baseline read its training rows) may read the storage as it is freed:
    a CI run's fit beside the baseline gave other weights than the same fit after it."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def from_bytes(raw: bytes) -> object:
    """What :func:`to_bytes` wrote."""
    # our own bytes from this process's modules, never a file: full unpickling is safe here
    return torch.load(io.BytesIO(raw), weights_only=False)


def spawnable(*modules: nn.Module) -> bool:
    """Whether a spawned worker can rebuild ``modules`` (picklable, and every class
    importable by name rather than defined in ``__main__``)."""
    try:
        pickle.dumps(modules)
    except (pickle.PicklingError, AttributeError, TypeError):
        return False
    return all(type(m).__module__ != "__main__" for mod in modules for m in mod.modules())


@contextmanager
def spawn_pool(workers: int, lines: int = 0) -> Iterator[ProcessPoolExecutor]:
    """A pool of ``workers`` spawned processes, for a ``with`` block. Its workers ignore
    Ctrl-C, which the terminal sends to the whole process group: the parent gets it too,
    and an error or Ctrl-C leaving the block stops them at once rather than waiting for
    their work (whose tracebacks would bury the parent's one-line message).

    ``lines``: the progress bars the workers draw on stderr (tqdm positions 0 to
    ``lines`` - 1). A stopped worker's bar is left where it was drawn, the cursor at the end
    of the first one's line, so the block's end moves past them all: the parent's message
    then starts a line of its own instead of running on from a bar."""
    pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"),
                               initializer=_init_worker, initargs=(os.getpid(),))
    try:
        yield pool
    except BaseException:
        _stop(pool)
        if lines > 0:
            sys.stderr.write("\n" * lines)
            sys.stderr.flush()
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _stop(pool: ProcessPoolExecutor) -> None:
    """Terminate a pool's workers mid-task (Python 3.14's ``terminate_workers``; before
    it, by its process table, which the executor has kept by that name since 3.2)."""
    if hasattr(pool, "terminate_workers"):
        pool.terminate_workers()
        return
    for proc in list((getattr(pool, "_processes", None) or {}).values()):
        proc.terminate()


def _init_worker(parent: int) -> None:
    """A pool worker's start: SIGINT is left to the parent, which stops its workers, and
    progress bars take a thread lock, not tqdm's default one shared between processes (a
    named semaphore, which a terminated worker cannot release: the resource tracker then
    warns of it at the parent's exit, under its one-line message); the worker ends once its
    ``parent`` (the pool's process) is gone (:func:`_exit_with_parent`)."""
    import threading

    from tqdm import tqdm

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    tqdm.set_lock(threading.RLock())
    # the parent's id as it gave it: one killed while this interpreter started is gone
    threading.Thread(target=_exit_with_parent, args=(parent,), daemon=True).start()


#: how often a worker looks whether its parent still lives, in seconds
_PARENT_POLL_S = 0.5


def _exit_with_parent(parent: int) -> None:
    """End this worker once its parent is gone: a parent killed outright (SIGKILL, the OOM
    killer, a CI runner's hard cancel) cannot stop its workers, which had gone on with
    their tasks, holding cores and memory, orphaned (measured: two workers alive 26 s after
    their parent's SIGKILL, past their 3 s tasks; one from a killed `rfe reference` for an
    hour)."""
    while os.getppid() == parent:
        time.sleep(_PARENT_POLL_S)
    os._exit(1)
