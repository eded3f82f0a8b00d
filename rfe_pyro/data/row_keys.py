"""The rows a run was trained on, recognized in another table.

A score against the true friction on rows the run learned from is no held-out figure, and a
user who estimates or evaluates a log cut from the training file would otherwise read it as
one. A row is recognized by its state and forces (slips, load and the observed forces): it
is a training row when a training row agrees with it in every one of them within
:data:`TOLERANCE` of that column's sd over the training rows, so that the same values read
back from float32 storage, from a CSV written with C's ``%g`` (six significant digits, at
most 0.06 of the tolerance on the demo's loads) or through a unit conversion and back (slip
angles in degrees) are the same row, and a rounding that changes a value past it is not.
Two distinct measured rows agree so closely in all five values only by accident (none of the
demo's 20,072 test rows is within it of one of its 46,260 training rows; tested), but a log
quantized coarsely (a standstill's zeros) can repeat rows exactly: their count is a note
until it reaches :data:`~rfe_pyro.inference.log_warnings.TRAINING_WARN_SHARE` of the scores.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

__all__ = ["TrainingRows", "TOLERANCE"]

#: how close (in each column's training sd, every column at once) a row is to a training row
#: to be one
TOLERANCE = 1e-4


@dataclass(frozen=True)
class TrainingRows:
    """A run's training rows over ``columns``, each scaled by ``scale`` (the column's sd over
    them; 1 where it is 0): :meth:`of` says which rows of another table are among them."""

    points: np.ndarray
    columns: tuple[str, ...]
    scale: np.ndarray
    tree: cKDTree = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.points.ndim != 2 or self.points.shape[1] != len(self.columns):
            raise ValueError("points must be a (rows, columns) array, a column per name")
        if self.scale.shape != (len(self.columns),) or not (self.scale > 0).all():
            raise ValueError("scale must hold one positive value per column")
        object.__setattr__(self, "tree", cKDTree(self.points / self.scale))

    def __reduce__(self):  # sent to a worker without the tree, which it rebuilds
        return (TrainingRows, (self.points, self.columns, self.scale))

    @classmethod
    def of_frame(cls, df: pd.DataFrame, columns: Sequence[str]) -> TrainingRows:
        """The training rows of the table ``df``."""
        points = _values(df, columns)
        sd = points.std(axis=0) if len(points) else np.ones(len(columns))
        return cls(points, tuple(columns), np.where(sd > 0, sd, 1.0))

    def of(self, df: pd.DataFrame) -> np.ndarray:
        """A bool per row of ``df``: is it one of the training rows?"""
        if not len(self.points) or not len(df):
            return np.zeros(len(df), dtype=bool)
        x = _values(df, self.columns) / self.scale
        ok = np.isfinite(x).all(axis=1)
        found = np.zeros(len(df), dtype=bool)
        dist, _ = self.tree.query(x[ok], p=np.inf, distance_upper_bound=TOLERANCE)
        found[ok] = np.isfinite(dist)
        return found


def _values(df: pd.DataFrame, columns: Sequence[str]) -> np.ndarray:
    return df[list(columns)].to_numpy(dtype=np.float64)
