"""The shared set-up of the notebooks: one call instead of a pasted cell.

>>> from rfe_pyro.notebook import setup
>>> SMOKE, STEPS = setup()
"""

from __future__ import annotations

import os
import warnings

__all__ = ["setup", "small_dataset"]


def setup(seed: int = 0, steps: int = 4000, smoke_steps: int = 400) -> tuple[bool, int]:
    """Seed Pyro (random, numpy, torch), use one intra-op thread (the networks are tiny),
    quiet arviz's 1.0 announcement; return (SMOKE, STEPS): SMOKE is true in CI, where each
    notebook runs at small sizes in under two minutes."""
    import pyro
    import torch

    warnings.filterwarnings("ignore", category=FutureWarning)
    torch.set_num_threads(1)
    pyro.set_rng_seed(seed)
    smoke = "CI" in os.environ
    return smoke, smoke_steps if smoke else steps


def small_dataset(smoke: bool, seed: int = 1, **config):
    """(train, test, meta) of the small simulated dataset; fewer runs when ``smoke``."""
    from rfe_pyro.simulation.dataset import SimConfig, simulate_dataset

    counts = ({"train": {"B/A": 1, "CBM": 1, "SIS": 1, "Slalom36": 1, "SS": 1},
               "test": {"CB": 1, "HSW": 1}} if smoke else None)
    return simulate_dataset(SimConfig(seed=seed, scale="small", split_counts=counts, **config),
                            progress=False)
