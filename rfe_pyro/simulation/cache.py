"""A folder of simulated datasets, so that notebooks and tests simulate each one once.

The simulator is deterministic (the same configuration gives the same bytes) and slow in
Python (about 10 ms per sample on two cores), while every notebook wants the same small
dataset. :func:`cached_dataset` keys a dataset by everything that decides its bytes: the
configuration, the tire files' contents and the source of the simulator and the tire model.
Change any of them and the key changes, so a cached dataset is never stale; nothing in the
folder is ever removed or replaced.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import pandas as pd

from rfe_pyro.data.outputs import OutputError, sha256_file
from rfe_pyro.simulation.dataset import SimConfig, simulate_dataset, write_dataset

__all__ = ["dataset_key", "cached_dataset", "read_dataset"]

#: the packages whose source decides a simulated dataset's bytes
_SOURCES = ("simulation", "physics")


def _source_digest() -> str:
    root = Path(__file__).parents[1]
    h = hashlib.sha256()
    for pkg in _SOURCES:
        for path in sorted((root / pkg).glob("*.py")):
            h.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes())
    return h.hexdigest()


def dataset_key(cfg: SimConfig) -> str:
    """The name of ``cfg``'s dataset in a cache: 16 hex digits of a SHA-256 over the
    configuration, its tire files' bytes and the simulator's source."""
    front, rear = cfg.tires()
    h = hashlib.sha256()
    h.update(json.dumps(dataclasses.asdict(cfg), sort_keys=True, default=str).encode())
    for tire in (front, rear):
        h.update(sha256_file(tire.source).encode())
    h.update(_source_digest().encode())
    return h.hexdigest()[:16]


def read_dataset(folder: str | Path) -> tuple[pd.DataFrame, pd.DataFrame, dict]:
    """(train, test, meta) of a dataset folder that `rfe simulate` or the cache wrote."""
    folder = Path(folder)
    return (pd.read_parquet(folder / "train.parquet"), pd.read_parquet(folder / "test.parquet"),
            json.loads((folder / "meta.json").read_text()))


def cached_dataset(cfg: SimConfig, cache: str | Path | None, progress: bool = False,
                   ) -> tuple[pd.DataFrame, pd.DataFrame, dict]:
    """(train, test, meta) of ``cfg``: read from ``cache`` if it holds them, else simulated
    and stored there (built beside and renamed into place, as every output is). With
    ``cache`` None, simulated and not stored. The frames equal what
    :func:`simulate_dataset` returns, and meta its JSON form (tested)."""
    if cache is None:
        return simulate_dataset(cfg, progress=progress)
    root = Path(cache).expanduser()
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"{root}: cannot be the dataset cache ({e.strerror}); give a folder "
                          "you can write, or no cache") from None
    folder = root / f"dataset-{dataset_key(cfg)}"
    if (folder / "meta.json").is_file():
        return read_dataset(folder)
    train, test, meta = simulate_dataset(cfg, progress=progress)
    try:
        write_dataset(folder, train, test, meta)
    except OutputError:
        # another process stored it meanwhile, or is storing it now: its bytes are these
        if not folder.exists() and not (root / f".{folder.name}.lock").exists():
            raise
    return train, test, json.loads(json.dumps(meta))
