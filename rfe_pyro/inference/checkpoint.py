"""A fit's checkpoint: everything that changes during :func:`~rfe_pyro.inference.svi.fit`
(parameters, optimizer, schedule, minibatch position, early stopping, random streams),
written atomically and loaded by weights-only unpickling, so a resumed fit equals an
uninterrupted one."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import pyro
import torch

from rfe_pyro.inference.batches import Minibatches
from rfe_pyro.inference.convergence import EarlyStopping, FitResult

__all__ = ["FitState", "save_checkpoint", "load_checkpoint", "restore_checkpoint"]


@dataclass
class FitState:
    """Everything that changes during a fit; what a checkpoint stores."""

    stopper: EarlyStopping
    step: int = 0
    running: float | None = None
    res: FitResult = field(default_factory=FitResult)


def _rng_state() -> dict:
    st = pyro.util.get_rng_state()
    name, keys, pos, has_gauss, cached = st["numpy"]
    # plain types only, so the checkpoint loads with torch.load(weights_only=True)
    return {"torch": st["torch"], "random": st["random"],
            "numpy": [name, keys.tolist(), pos, has_gauss, cached]}


def _set_rng_state(st: dict) -> None:
    import numpy as np

    name, keys, pos, has_gauss, cached = st["numpy"]
    pyro.util.set_rng_state({"torch": st["torch"], "random": st["random"],
                             "numpy": (name, np.asarray(keys, dtype=np.uint32), pos, has_gauss,
                                       cached)})


def save_checkpoint(path: Path, state: FitState, model, guide, opt, batches: Minibatches,
                    meta: dict, sched, guide_built: dict | None = None) -> None:
    from rfe_pyro.data.validation import atomic_path

    blob = {"meta": meta, "step": state.step, "running": state.running,
            "stopper": state.stopper.state_dict(), "res": state.res.to_dict(),
            "model": model.state_dict(), "guide": guide.state_dict(),
            "opt": opt.state_dict(), "batches": batches.state_dict(), "rng": _rng_state(),
            "sched": sched.state_dict(),
            **({"guide_built": guide_built} if guide_built is not None else {})}
    with atomic_path(path) as tmp:
        torch.save(blob, tmp)


def load_checkpoint(path: str | Path) -> dict:
    """A checkpoint written by :func:`~rfe_pyro.inference.svi.fit` (weights-only unpickling)."""
    return torch.load(path, weights_only=True, map_location="cpu")


def restore_checkpoint(blob: dict, model, guide, opt, batches: Minibatches,
                       stopper: EarlyStopping) -> FitState:
    model.load_state_dict(blob["model"])
    guide.load_state_dict(blob["guide"])
    opt.load_state_dict(blob["opt"])
    batches.load_state_dict(blob["batches"])
    stopper.load_state_dict(blob["stopper"])
    _set_rng_state(blob["rng"])
    return FitState(stopper, step=blob["step"], running=blob["running"],
                    res=FitResult(**blob["res"]))
