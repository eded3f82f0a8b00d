"""The test rows' reference posteriors, computed once and reused by every evaluation of them.

:func:`~rfe_pyro.evaluation.evaluate.evaluate`'s references (the noisy-input oracle, the
noise-free oracle and the paper's discrete Bayes) depend on the data alone: the rows scored,
the true tire, the noise model, the friction prior and the quadrature's settings, never on
the run. They are most of an evaluation's cost (the oracle integrates 75 state nodes at 202
friction values per row), so several runs evaluated on one dataset need them once.
:func:`compute_references` gives their read-outs per row under a key
(:func:`references_key`: a SHA-256 over everything they depend on, the source that computes
them included, so that a key never names stale numbers); ``rfe evaluate --references FILE``
keeps them in a file (:func:`save_references`, :func:`load_references`), which a later
evaluation of the same rows reuses and one of other rows or settings leaves as it is.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from rfe_pyro.data.outputs import ordinary_mode
from rfe_pyro.data.validation import DataError
from rfe_pyro.physics.tir import TireParams
from rfe_pyro.references.oracle import discrete_bayes, exact_posterior, oracle_prior_range

__all__ = ["FIELDS", "References", "references_key", "compute_references", "save_references",
           "load_references"]

#: each reference's read-outs per row: what its scores and the evaluation's row table use
FIELDS = {"oracle": ("mean", "sd", "nll", "pit", "quantiles"),
          "oracle_clean": ("mean", "nll", "pit", "quantiles"),
          "grid": ("mean", "nll", "pit")}
#: the states each reference conditions on: measured, or the simulator's true ones
_STATES = ("kappa", "alpha", "Fz")
_TRUE_STATES = ("kappa_true", "alpha_true", "Fz_true")
#: the source files whose code decides the references' numbers (a key covers them)
_SOURCES = ("references/oracle.py", "physics/magic_formula.py", "physics/tir.py",
            "evaluation/references.py")
_NOISE = ("force_std", "mz_std", "slip_rel_std")


@dataclass(frozen=True)
class References:
    """The reference posteriors' read-outs on ``rows`` test rows, under their ``key``:
    ``read_outs[name][field]`` for each name and field of :data:`FIELDS` (one value per
    row; ``quantiles`` one row of levels per row), and discrete Bayes' hypotheses
    ``levels``."""

    key: str
    rows: int
    read_outs: Mapping[str, Mapping[str, np.ndarray]]
    levels: np.ndarray


def _source_digest() -> bytes:
    root = Path(__file__).parents[1]
    h = hashlib.sha256()
    for rel in _SOURCES:
        h.update(rel.encode() + b"\0" + (root / rel).read_bytes())
    return h.digest()


def references_key(table: pd.DataFrame, observe: Sequence[str], tire: TireParams,
                   noise: Mapping, mu_mode: str, *, grid_size: int,
                   nodes: Sequence[int], taus: np.ndarray) -> str:
    """A SHA-256 over what the references on ``table``'s rows depend on: the rows' states
    (measured and true), forces and friction, the forces observed, the tire's values, the
    noise model, the friction prior (``mu_mode``), the grid, the state nodes, the quantile
    levels ``taus`` and the source of the code that computes them."""
    h = hashlib.sha256()
    h.update(json.dumps({"observe": list(observe), "noise": {k: noise[k] for k in _NOISE},
                         "mu_mode": mu_mode, "prior": list(oracle_prior_range(mu_mode)),
                         "grid_size": grid_size, "nodes": list(nodes), "tire": tire.values},
                        sort_keys=True, default=str).encode())
    h.update(np.ascontiguousarray(taus, dtype=np.float64).tobytes())
    h.update(len(table).to_bytes(8, "little"))
    for col in (*_STATES, *_TRUE_STATES, *observe, "mu"):
        h.update(col.encode() + b"\0")
        h.update(np.ascontiguousarray(table[col].to_numpy(np.float64)).tobytes())
    h.update(_source_digest())
    return h.hexdigest()


def compute_references(table: pd.DataFrame, observe: Sequence[str], tire: TireParams,
                       noise: Mapping, mu_mode: str, *, grid_size: int, nodes: Sequence[int],
                       taus: np.ndarray, progress: bool = False) -> References:
    """The three reference posteriors on ``table``'s rows (each row's measured and true
    states, its forces in the order of ``observe`` and its friction ``mu``): the oracle
    given the measured states (their noise integrated out at ``nodes``), given the true
    ones, and discrete Bayes over the paper's levels; each read at ``table``'s truth."""
    y = table["mu"].to_numpy(np.float64)
    obs = table[list(observe)].to_numpy(np.float64)
    kw = dict(observe=tuple(observe), force_std=noise["force_std"], mz_std=noise["mz_std"],
              slip_rel_std=noise["slip_rel_std"], mu_range=oracle_prior_range(mu_mode),
              grid_size=grid_size, mu_true=y, progress=progress)
    noisy = exact_posterior(tire, table[list(_STATES)].to_numpy(), obs, noisy_inputs=True,
                            nodes=tuple(nodes), **kw)
    clean = exact_posterior(tire, table[list(_TRUE_STATES)].to_numpy(), obs,
                            noisy_inputs=False, **kw)
    disc = discrete_bayes(tire, table[list(_STATES)].to_numpy(), obs, tuple(observe),
                          noise["force_std"], noise["mz_std"], mu_true=y)
    read_outs = {
        "oracle": {"mean": noisy.mean, "sd": noisy.sd, "nll": noisy.nll, "pit": noisy.pit,
                   "quantiles": noisy.quantiles(taus)},
        "oracle_clean": {"mean": clean.mean, "nll": clean.nll, "pit": clean.pit,
                         "quantiles": clean.quantiles(taus)},
        "grid": {"mean": disc.mean, "nll": disc.nll, "pit": disc.pit}}
    key = references_key(table, observe, tire, noise, mu_mode, grid_size=grid_size,
                         nodes=nodes, taus=taus)
    return References(key, len(table), read_outs, np.asarray(disc.levels, dtype=np.float64))


def save_references(refs: References, path: str | Path) -> bool:
    """Write ``refs`` to ``path`` (NumPy's .npz) when nothing is there: built beside it and
    linked into place whole, so that a reader never sees part of it and a file that
    another evaluation wrote meanwhile is kept. Returns whether this call wrote it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)  # a new folder, as for every output
    arrays = {f"{name}.{field}": np.asarray(values)
              for name, fields in refs.read_outs.items() for field, values in fields.items()}
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:  # a file object: np.savez adds no suffix to it
            np.savez(f, key=np.array(refs.key), rows=np.array(refs.rows),
                     levels=refs.levels, **arrays)
        ordinary_mode(tmp)
        try:
            os.link(tmp, path)  # fails, rather than replaces, where a file is already
        except FileExistsError:
            return False
        return True
    finally:
        os.unlink(tmp)


def load_references(path: str | Path) -> References:
    """What :func:`save_references` wrote; a :class:`DataError` naming ``path`` for any
    other file."""
    path = Path(path)
    need = ["key", "rows", "levels", *(f"{n}.{f}" for n, fs in FIELDS.items() for f in fs)]

    def refused(why: str) -> DataError:
        return DataError(f"{path}: not a references file of rfe evaluate --references "
                         f"({why}); give a new path to write one there")

    try:
        z = np.load(path, allow_pickle=False)
        if isinstance(z, np.lib.npyio.NpzFile):
            with z:
                data = {k: z[k] for k in need if k in z.files}
        else:  # a .npy file: one array
            data = None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise refused(f"{type(exc).__name__}: {exc}") from None
    if data is None:
        raise refused("one array, not an .npz archive")
    if missing := [k for k in need if k not in data]:
        raise refused(f"no {missing[0]!r}")
    rows = int(data["rows"])
    read_outs = {n: {f: data[f"{n}.{f}"] for f in fs} for n, fs in FIELDS.items()}
    if any(len(v) != rows for fs in read_outs.values() for v in fs.values()):
        raise refused(f"its read-outs do not all have its {rows} rows")
    key, levels = str(data["key"]), data["levels"]
    return References(key, rows, read_outs, levels)
