"""rfe_pyro: road friction estimation by amortized variational inference, on Pyro.

The public API for notebooks: ``rfe_pyro.train_run(frame, out_dir, model_spec, guide_spec,
config)`` trains and saves a run, ``rfe_pyro.load_run(run_dir)`` reloads it (user parts
included, by the import path their registry entry records). The packages, by job:
``physics`` (tire models), ``simulation``, ``data``, ``inference``, ``evaluation``,
``references``, ``plots`` and ``cli``.
"""

from __future__ import annotations

from typing import Any

from rfe_pyro._version import __version__

__all__ = ["train_run", "load_run", "resume_run", "__version__"]


def __getattr__(name: str) -> Any:
    # imported on first use: the models and guides packages import rfe_pyro's lower layers,
    # so importing the workflow here eagerly would be circular
    if name in ("train_run", "load_run", "resume_run"):
        from rfe_pyro.inference import workflow

        return getattr(workflow, name)
    raise AttributeError(f"module 'rfe_pyro' has no attribute {name!r}")
