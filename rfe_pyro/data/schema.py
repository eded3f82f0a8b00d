"""The data schema's names and the constants every layer shares, each in one place."""

from __future__ import annotations

import numpy as np

__all__ = ["WHEELS", "STATE_COLUMNS", "FORCE_COLUMNS", "REQUIRED", "OPTIONAL_NUMERIC",
           "OPTIONAL_KEYS", "TIME_UNITS",
           "SLIP_REF", "LOW_EXCITATION", "MU_LOC", "MU_SCALE", "excitation"]

#: the wheels' names in the ``wheel`` column, as the simulator writes them (and the default
#: wheels of a log with a column per wheel)
WHEELS: tuple[str, ...] = ("FL", "FR", "RL", "RR")
#: columns of a model's ``inputs`` tensor, in order
STATE_COLUMNS: tuple[str, ...] = ("kappa", "alpha", "Fz")
#: observable forces, a prefix or all of them
FORCE_COLUMNS: tuple[str, ...] = ("Fx", "Fy", "Mz")
#: columns every table in the schema has
REQUIRED: tuple[str, ...] = ("kappa", "alpha", "Fz", "Fx", "Fy")
#: optional numeric columns (validated when present)
OPTIONAL_NUMERIC: tuple[str, ...] = ("Mz", "mu", "t", "vx")
#: optional columns a log is read better with, passed on to an estimate's output: the
#: fusion's sequence keys and time, and the reference friction that scores the estimates
OPTIONAL_KEYS: tuple[str, ...] = ("run_id", "wheel", "t", "mu")
#: the units a log's time column ``t`` may come in, as seconds (the schema's unit, into
#: which a table's ``t`` is converted)
TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6}

#: the paper's low-excitation limits, |kappa| < 0.02 and |alpha| < 0.05 rad; also the slip
#: scales of the excitation measure
SLIP_REF = {"kappa": 0.02, "alpha": 0.05}
LOW_EXCITATION = SLIP_REF

#: centre and half-width of the simulated friction range 0.1..1.0: networks see
#: (mu - MU_LOC) / MU_SCALE and emit friction as MU_LOC + MU_SCALE * output
MU_LOC, MU_SCALE = 0.55, 0.3


def excitation(kappa: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Slip magnitude in units of the low-excitation limits: < 1 is low excitation."""
    return np.hypot(np.asarray(kappa) / SLIP_REF["kappa"], np.asarray(alpha) / SLIP_REF["alpha"])
