"""The shared set-up of the notebooks: one call instead of a pasted cell.

>>> from rfe_pyro.notebook import setup
>>> SMOKE, STEPS = setup()
"""

from __future__ import annotations

import os
import warnings

__all__ = ["setup", "small_dataset", "CACHE_ENV"]


def setup(seed: int = 0, steps: int = 4000, smoke_steps: int = 100) -> tuple[bool, int]:
    """Seed Pyro (random, numpy, torch), use one intra-op thread (the networks are tiny),
    quiet arviz's 1.0 announcement; return (SMOKE, STEPS): SMOKE is true in CI, where each
    notebook runs at small sizes (benchmarks/bench_notebooks.py gives how long each takes)."""
    import pyro
    import torch

    warnings.filterwarnings("ignore", category=FutureWarning)
    torch.set_num_threads(1)
    pyro.set_rng_seed(seed)
    smoke = "CI" in os.environ
    return smoke, smoke_steps if smoke else steps


#: the environment variable naming a folder where simulated datasets are kept (see
#: :mod:`rfe_pyro.simulation.cache`): set it and each dataset is simulated once
CACHE_ENV = "RFE_PYRO_CACHE"


def small_dataset(smoke: bool, seed: int = 1, **config):
    """(train, test, meta) of the small simulated dataset; fewer runs when ``smoke``. Read
    from the folder that ``$RFE_PYRO_CACHE`` names where it holds them, and kept there once
    simulated; simulated afresh without it."""
    from rfe_pyro.simulation.cache import cached_dataset
    from rfe_pyro.simulation.dataset import SimConfig

    counts = ({"train": {"B/A": 1, "CBM": 1, "SIS": 1, "Slalom36": 1, "SS": 1},
               "test": {"CB": 1, "HSW": 1}} if smoke else None)
    return cached_dataset(SimConfig(seed=seed, scale="small", split_counts=counts, **config),
                          os.environ.get(CACHE_ENV) or None)
