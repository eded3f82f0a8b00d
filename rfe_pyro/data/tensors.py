"""Tensors for inference: a table in the schema -> (inputs, obs, mu) tensors."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
import torch
from torch import Tensor

from rfe_pyro.data.schema import STATE_COLUMNS

__all__ = ["TireData", "CHUNK_BYTES", "rows_per_chunk", "run_codes", "frame_tensors",
           "held_out_runs"]

#: the largest temporary a chunked read-out builds, in bytes. Temporaries that fit a core's
#: cache stay in the allocator's heap and the cache; larger ones are mapped and unmapped by
#: the kernel on every operation (measured on the demo's guide, one thread: 99 quantiles on
#: 20,000 rows 10.5 s in chunks of 65,536 rows, 5.7 s of it in the kernel, against 2.7 s in
#: chunks of 256; the oracle's 3,000 rows 7.5 s in chunks of 48 rows, 5.5 s in chunks of 4)
CHUNK_BYTES = 1 << 19


def rows_per_chunk(per_row: int, itemsize: int = 4) -> int:
    """Rows per chunk when each row's largest temporary holds ``per_row`` values of
    ``itemsize`` bytes: as many as fit :data:`CHUNK_BYTES`, at least one. Read-outs are per
    row, so the chunking changes no value beyond the last bit (where torch's vectorized and
    scalar kernels meet; the demo's metrics came out byte for byte the same)."""
    return max(1, CHUNK_BYTES // (per_row * itemsize))


@dataclass(frozen=True)
class TireData:
    """``inputs`` (N, 3) = [kappa, alpha, Fz]; ``obs`` (N, n_forces); ``mu`` (N,) ground
    truth or NaN; ``run_id`` (N,) for grouping (-1 when unknown); ``maneuver`` (N,) the
    rows' maneuver as a code (the table's names in sorted order; -1 where a row names none),
    None when the table has no maneuver column."""

    inputs: Tensor
    obs: Tensor
    mu: Tensor
    run_id: Tensor
    observe: tuple[str, ...]
    maneuver: Tensor | None = None

    def __post_init__(self) -> None:
        n = self.inputs.shape[0]
        if self.inputs.shape != (n, 3):
            raise ValueError(f"inputs must be (N, 3), got {tuple(self.inputs.shape)}")
        if self.obs.shape != (n, len(self.observe)):
            raise ValueError(f"obs must be (N, {len(self.observe)}), got {tuple(self.obs.shape)}")
        if self.mu.shape != (n,) or self.run_id.shape != (n,):
            raise ValueError("mu and run_id must be (N,)")
        if self.maneuver is not None and self.maneuver.shape != (n,):
            raise ValueError("maneuver must be (N,)")

    def __len__(self) -> int:
        return self.inputs.shape[0]

    @classmethod
    def from_frame(cls, df: pd.DataFrame, observe: Sequence[str] = ("Fx", "Fy"),
                   dtype: torch.dtype = torch.float32) -> TireData:
        """From a validated table (see :mod:`rfe_pyro.data_io`)."""
        observe = tuple(observe)
        inputs, obs = frame_tensors(df, observe, dtype)
        mu = (torch.tensor(df["mu"].to_numpy(np.float64), dtype=dtype) if "mu" in df
              else torch.full((len(df),), float("nan"), dtype=dtype))
        run = (torch.tensor(run_codes(df["run_id"])) if "run_id" in df
               else torch.full((len(df),), -1, dtype=torch.int64))
        return cls(inputs, obs, mu, run, observe,
                   _maneuver_codes(df["maneuver"]) if "maneuver" in df else None)

    def subset(self, idx: Tensor | np.ndarray) -> TireData:
        idx = torch.as_tensor(idx)
        return TireData(self.inputs[idx], self.obs[idx], self.mu[idx], self.run_id[idx],
                        self.observe, None if self.maneuver is None else self.maneuver[idx])

    def split_runs(self, fraction: float, seed: int = 0, labelled: bool = False,
                   ) -> tuple[TireData, TireData]:
        """Hold out whole runs (about ``fraction`` of them) for validation; with
        ``labelled``, of the runs with ``mu`` on some row (see :func:`held_out_runs`)."""
        is_val = torch.isin(self.run_id, held_out_runs(self.run_id, fraction, seed,
                                                       self.mu if labelled else None))
        return self.subset(torch.nonzero(~is_val).flatten()), self.subset(
            torch.nonzero(is_val).flatten())


def held_out_runs(run_id: Tensor, fraction: float, seed: int, mu: Tensor | None = None,
                  ) -> Tensor:
    """The runs a training holds out for validation: about ``fraction`` of them, drawn with
    ``seed``. Given ``mu`` (NaN where a row has no label), of the runs with a label on some
    row: validation scores the fit against the friction, so a run without any is always
    trained on (with labels on every run, the same runs as without ``mu``). Raises
    ValueError where fewer than two runs can be drawn from."""
    if not 0 < fraction < 1:
        raise ValueError("validation fraction must be in (0, 1)")
    runs = torch.unique(run_id if mu is None else run_id[torch.isfinite(mu)])
    if len(runs) < 2 and mu is not None and len(torch.unique(run_id)) >= 2:
        raise ValueError(f"friction labels (mu) on {len(runs)} of "
                         f"{len(torch.unique(run_id))} runs: training needs them on at least "
                         "two, one to learn from and one held out to validate the fit (a row "
                         "without mu is an unlabelled row)")
    if len(runs) < 2:
        what = ("has no run_id column" if bool((runs < 0).all())
                else f"holds one run (run_id {int(runs[0])})")
        raise ValueError(f"need at least two runs to hold one out for validation, but the "
                         f"table {what}: give each recorded run its own run_id "
                         "(validation holds out whole runs, so that no run is both "
                         "fitted and scored)")
    g = torch.Generator().manual_seed(seed)
    n_val = max(1, round(fraction * len(runs)))
    return runs[torch.randperm(len(runs), generator=g)[:n_val]]


def _maneuver_codes(names: pd.Series) -> Tensor:
    """Each row's maneuver name as its index in the table's sorted names; -1 where none."""
    text = names.astype("string").str.strip()
    text = text.where(text.notna() & (text != ""))
    cat = pd.Categorical(text, categories=sorted(text.dropna().unique()))
    return torch.tensor(np.asarray(cat.codes, dtype=np.int64))


def frame_tensors(df: pd.DataFrame, observe: Sequence[str] = ("Fx", "Fy"),
                  dtype: torch.dtype = torch.float32) -> tuple[Tensor, Tensor]:
    """The states (N, 3) and the ``observe`` forces (N, k) of a validated table: what a
    read-out needs, without :class:`TireData`'s labels, runs and maneuvers (whose codes cost
    a real-time loop's call more than its networks do)."""
    observe = tuple(observe)
    missing = [c for c in (*STATE_COLUMNS, *observe) if c not in df.columns]
    if missing:
        raise ValueError(f"table lacks column(s) {missing} needed for observe={observe}")

    def t(cols: Sequence[str]) -> Tensor:
        # column by column (a frame's selection of several columns copies it first), laid
        # out as that selection's array was: column-major, the (N, k) view of (k, N). The
        # tensor keeps the strides, and the networks' kernels round a column-major input
        # otherwise than a row-major one: a run's bytes depend on it (tested)
        return torch.tensor(np.stack([df[c].to_numpy(np.float64) for c in cols]).T,
                            dtype=dtype)

    return t(STATE_COLUMNS), t(observe)


def run_codes(run_id: pd.Series) -> np.ndarray:
    """Integer run ids as they are; names (a logger's ``"2026-05-01 run 3"``) as codes in
    order of appearance: the tensors only need to tell runs apart."""
    if pd.api.types.is_numeric_dtype(run_id) and not pd.api.types.is_bool_dtype(run_id):
        return run_id.to_numpy(np.int64, copy=True)
    return pd.factorize(run_id)[0].astype(np.int64)
