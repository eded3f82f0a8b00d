"""Input validation for tables of tire data, with errors that name file, row and column."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pandas as pd

__all__ = ["DataError", "require_columns", "check_finite", "check_positive", "atomic_path"]


class DataError(ValueError):
    """Bad input data; the message names the file, and the row and column when known."""


def _where(source: str, row: int | None = None, column: str | None = None) -> str:
    parts = [source]
    if row is not None:
        parts.append(f"row {row}")  # 1-based data row, header excluded
    if column is not None:
        parts.append(f"column {column!r}")
    return ", ".join(parts)


def require_columns(df: pd.DataFrame, columns: Iterable[str], source: str) -> None:
    """Fail naming every missing column and what the file has instead."""
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise DataError(
            f"{source}: missing column(s) {', '.join(map(repr, missing))}; "
            f"the file has {', '.join(map(repr, df.columns)) or 'no columns'}"
        )


def _first_bad(df: pd.DataFrame, columns: Iterable[str],
               bad: Callable[[np.ndarray], np.ndarray]) -> Iterator[tuple[int, str, object]]:
    for c in columns:
        values = pd.to_numeric(df[c], errors="coerce").to_numpy(dtype=float)
        idx = np.flatnonzero(bad(values))
        if idx.size:
            yield int(idx[0]), c, df[c].iloc[idx[0]]


def check_finite(df: pd.DataFrame, columns: Iterable[str], source: str) -> None:
    """Every value a finite number; else name the first bad row and column."""
    for i, c, v in _first_bad(df, columns, lambda x: ~np.isfinite(x)):
        raise DataError(f"{_where(source, i + 1, c)}: value {v!r} is not a finite number")


def check_positive(df: pd.DataFrame, columns: Iterable[str], source: str) -> None:
    """Every value > 0 (normal loads); else name the first bad row and column."""
    for i, c, v in _first_bad(df, columns, lambda x: ~(x > 0)):
        raise DataError(f"{_where(source, i + 1, c)}: value {v!r} must be > 0")


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename onto it only if the block succeeds.

    A failure leaves no partial output behind.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()
