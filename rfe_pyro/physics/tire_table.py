"""Evaluate the Magic Formula on a table of tire states (the ``rfe tire`` command)."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import torch

from rfe_pyro.data.validation import (
    FZ_MIN_MEDIAN_N,
    DataError,
    check_finite,
    check_positive,
    require_columns,
)
from rfe_pyro.physics.magic_formula import magic_formula
from rfe_pyro.physics.tir import TireParams

__all__ = ["TIRE_INPUT_COLUMNS", "TIRE_OUTPUT_COLUMNS", "evaluate_table"]

TIRE_INPUT_COLUMNS = ("Fz_N", "kappa", "alpha_rad", "gamma_rad", "Vx_mps")
TIRE_OPTIONAL_COLUMNS = ("LMUX", "LMUY")
TIRE_OUTPUT_COLUMNS = ("Fx_N", "Fy_N", "Mz_Nm", "mux", "muy")
#: input column -> the .tir limits the Magic Formula clamps it to
_LIMITS = {"Fz_N": ("FZMIN", "FZMAX"), "kappa": ("KPUMIN", "KPUMAX"),
           "alpha_rad": ("ALPMIN", "ALPMAX"), "gamma_rad": ("CAMMIN", "CAMMAX")}


def clamped_rows(tire: TireParams, df: pd.DataFrame) -> np.ndarray:
    """(N,) bool: the rows with an input outside the tire file's range of validity, which
    the Magic Formula evaluates at the limit instead."""
    out = np.zeros(len(df), dtype=bool)
    for col, (lo, hi) in _LIMITS.items():
        x = pd.to_numeric(df[col]).to_numpy(float)
        low = tire[lo] if col != "Fz_N" else 0.0  # MFeval clips Fz at 0 and FZMAX only
        out |= (x < low) | (x > tire[hi])
    return out


def evaluate_table(tire: TireParams, df: pd.DataFrame, source: str = "<table>") -> pd.DataFrame:
    """Validate ``df`` and return its input columns plus Fx, Fy, Mz, mux, muy (float64).

    LMUX and LMUY default to 1 when absent. The inputs are written back as given, with a
    ``clamped`` column (1 where the Magic Formula evaluated an input at the tire file's
    limit). Raises :class:`~rfe_pyro.validation.DataError` naming the row and column of the
    first bad value, and for slip angles in degrees or loads in kN.
    """
    require_columns(df, TIRE_INPUT_COLUMNS, source)
    df = df.copy()
    for c in TIRE_OPTIONAL_COLUMNS:
        if c not in df.columns:
            df[c] = 1.0
    cols = TIRE_INPUT_COLUMNS + TIRE_OPTIONAL_COLUMNS
    check_finite(df, cols, source)
    check_positive(df, ("Fz_N", "LMUX", "LMUY"), source)
    for col in ("alpha_rad", "gamma_rad"):
        big = np.flatnonzero(np.abs(pd.to_numeric(df[col]).to_numpy(float)) > math.pi / 2)
        if big.size:
            raise DataError(f"{source}, row {big[0] + 1}, column {col!r}: "
                            f"{df[col].iloc[big[0]]:g} exceeds pi/2 rad; the column looks "
                            "like degrees: convert it (rad = deg * pi / 180)")
    med = float(np.median(pd.to_numeric(df["Fz_N"])))
    if med < FZ_MIN_MEDIAN_N:
        raise DataError(f"{source}, column 'Fz_N': median load {med:g} N is far below a "
                        "tire's (kilonewtons); the column looks like kN: multiply it by 1000")
    x = {c: torch.tensor(pd.to_numeric(df[c]).to_numpy(float), dtype=torch.float64) for c in cols}
    with torch.no_grad():
        out = magic_formula(tire, x["Fz_N"], x["kappa"], x["alpha_rad"], x["gamma_rad"],
                            x["Vx_mps"], x["LMUX"], x["LMUY"])
    res = df[list(cols)].astype(float)
    for name, col in zip(("Fx", "Fy", "Mz", "mux", "muy"), TIRE_OUTPUT_COLUMNS, strict=True):
        res[col] = getattr(out, name).numpy()
    res["clamped"] = clamped_rows(tire, df).astype(np.int8)
    return res
