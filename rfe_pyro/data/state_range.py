"""The states a run was trained on, and the rows of a log that lie beyond them.

A run's guide is checked over the box of its training table's states (every run of the
training split, held-out runs included: the refit's envelope,
:class:`~rfe_pyro.inference.objectives.StateEnvelope`, and its check span the same box), and
its decoder learned the forces there. Beyond it an estimate is an extrapolation that no
check of the run has seen: a heavier vehicle's loads, a drift's slip angles, or loads in
another unit (kgf passes every unit check of a table alone, since the forces' ratios to the
load do not change). :class:`StateRange` records the box in the run (``config.json``'s
``data.states``) and says, row by row, which side of it a row is on.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass

import numpy as np
import pandas as pd

__all__ = ["StateRange", "BEYOND", "LOAD_UNITS", "load_unit_hint"]

#: the ways a row can lie beyond the box, in the order they are reported
BEYOND = ("|kappa|", "|alpha|", "Fz below", "Fz above")
#: loads in these units (N per unit) are the training's loads divided by the factor: named
#: when the log's median load is within :data:`_UNIT_TOLERANCE` of such a ratio
LOAD_UNITS = {"kgf": 9.80665, "lbf": 4.4482216}
_UNIT_TOLERANCE = 0.25


@dataclass(frozen=True)
class StateRange:
    """The largest |kappa| and |alpha| [rad], the load's range and median [N] of ``rows``
    training rows."""

    kappa_max: float
    alpha_max: float
    fz_min: float
    fz_max: float
    fz_median: float
    rows: int

    def __post_init__(self) -> None:
        values = (self.kappa_max, self.alpha_max, self.fz_min, self.fz_max, self.fz_median)
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"a state range needs finite bounds, got {values}")
        if self.kappa_max < 0 or self.alpha_max < 0:
            raise ValueError("kappa_max and alpha_max are magnitudes: >= 0")
        if not 0 < self.fz_min <= self.fz_median <= self.fz_max:
            raise ValueError(f"loads need 0 < fz_min <= fz_median <= fz_max, got "
                             f"{self.fz_min}, {self.fz_median}, {self.fz_max}")
        if self.rows < 1:
            raise ValueError(f"rows must be >= 1, got {self.rows}")

    @classmethod
    def of(cls, kappa: np.ndarray, alpha: np.ndarray, fz: np.ndarray) -> StateRange:
        """The range of these rows' states (alpha in rad)."""
        fz = np.asarray(fz, dtype=float)
        return cls(kappa_max=float(np.abs(kappa).max()), alpha_max=float(np.abs(alpha).max()),
                   fz_min=float(fz.min()), fz_max=float(fz.max()),
                   fz_median=float(np.median(fz)), rows=len(fz))

    @classmethod
    def of_frame(cls, df: pd.DataFrame) -> StateRange:
        """The range of a table in the schema (its kappa, alpha and Fz columns)."""
        return cls.of(df["kappa"].to_numpy(), df["alpha"].to_numpy(), df["Fz"].to_numpy())

    def beyond(self, kappa: np.ndarray, alpha: np.ndarray, fz: np.ndarray,
               ) -> dict[str, np.ndarray]:
        """Per way of :data:`BEYOND`, which rows lie beyond the box that way."""
        fz = np.asarray(fz)
        return {"|kappa|": np.abs(kappa) > self.kappa_max,
                "|alpha|": np.abs(alpha) > self.alpha_max,
                "Fz below": fz < self.fz_min, "Fz above": fz > self.fz_max}

    def describe(self) -> str:
        return (f"|kappa| <= {self.kappa_max:.3g}, |alpha| <= {self.alpha_max:.3g} rad, Fz "
                f"{self.fz_min:,.0f}-{self.fz_max:,.0f} N (median {self.fz_median:,.0f} N)")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping) -> StateRange:
        return cls(**{k: d[k] for k in ("kappa_max", "alpha_max", "fz_min", "fz_max",
                                         "fz_median", "rows")})


def load_unit_hint(log_median: float, states: StateRange) -> str | None:
    """What a log's median load beyond the training's range suggests, in words: the factor
    to the training's median, and a unit whose factor it is (kgf, lbf); None within range."""
    if states.fz_min <= log_median <= states.fz_max or not log_median > 0:
        return None
    ratio = states.fz_median / log_median
    side = "below" if ratio > 1 else "above"
    hint = (f"the log's median load {log_median:,.4g} N is {max(ratio, 1 / ratio):.3g} times "
            f"{side} the training's {states.fz_median:,.0f} N")
    for unit, factor in LOAD_UNITS.items():
        if abs(math.log(ratio / factor)) < _UNIT_TOLERANCE:
            return (f"{hint}, as a column in {unit} would be: multiply it by {factor:g} to "
                    "give newtons")
    return hint + " (another vehicle, or another unit)"
