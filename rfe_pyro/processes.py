"""Work spread over spawned processes: modules sent as bytes, one pool context.

A spawned worker starts a fresh interpreter, so what it runs must be importable by name: a
module whose class is defined in a notebook's ``__main__`` cannot be rebuilt there, and the
caller runs such work in its own process instead (:func:`spawnable`). Workers are spawned,
never forked: a forked child inherits torch's thread pools mid-state.
"""

from __future__ import annotations

import io
import multiprocessing as mp
import pickle
from concurrent.futures import ProcessPoolExecutor

import torch
from torch import nn

__all__ = ["module_bytes", "module_from_bytes", "spawnable", "spawn_pool"]


def module_bytes(module: object) -> bytes:
    """``module`` (a module, or a tuple of them) as bytes for a spawned worker."""
    buf = io.BytesIO()
    torch.save(module, buf)
    return buf.getvalue()


def module_from_bytes(raw: bytes) -> object:
    """What :func:`module_bytes` wrote."""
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


def spawn_pool(workers: int) -> ProcessPoolExecutor:
    """A pool of ``workers`` spawned processes."""
    return ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"))
