"""Evaluate the Magic Formula on a table of tire states (the ``rfe tire`` command)."""

from __future__ import annotations

import pandas as pd
import torch

from .magic_formula import magic_formula
from .tir import TireParams
from .validation import check_finite, check_positive, require_columns

__all__ = ["TIRE_INPUT_COLUMNS", "TIRE_OUTPUT_COLUMNS", "evaluate_table"]

TIRE_INPUT_COLUMNS = ("Fz_N", "kappa", "alpha_rad", "gamma_rad", "Vx_mps")
TIRE_OPTIONAL_COLUMNS = ("LMUX", "LMUY")
TIRE_OUTPUT_COLUMNS = ("Fx_N", "Fy_N", "Mz_Nm", "mux", "muy")


def evaluate_table(tire: TireParams, df: pd.DataFrame, source: str = "<table>") -> pd.DataFrame:
    """Validate ``df`` and return its input columns plus Fx, Fy, Mz, mux, muy (float64).

    LMUX and LMUY default to 1 when absent. Raises :class:`~rfe_pyro.validation.DataError`
    naming the row and column of the first bad value.
    """
    require_columns(df, TIRE_INPUT_COLUMNS, source)
    df = df.copy()
    for c in TIRE_OPTIONAL_COLUMNS:
        if c not in df.columns:
            df[c] = 1.0
    cols = TIRE_INPUT_COLUMNS + TIRE_OPTIONAL_COLUMNS
    check_finite(df, cols, source)
    check_positive(df, ("Fz_N", "LMUX", "LMUY"), source)
    x = {c: torch.tensor(pd.to_numeric(df[c]).to_numpy(float), dtype=torch.float64) for c in cols}
    with torch.no_grad():
        out = magic_formula(tire, x["Fz_N"], x["kappa"], x["alpha_rad"], x["gamma_rad"],
                            x["Vx_mps"], x["LMUX"], x["LMUY"])
    res = df[list(cols)].astype(float)
    for name, col in zip(("Fx", "Fy", "Mz", "mux", "muy"), TIRE_OUTPUT_COLUMNS, strict=True):
        res[col] = getattr(out, name).numpy()
    return res
