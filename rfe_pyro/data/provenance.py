"""Where a run's data came from: absolute path, path relative to the run, SHA-256.

The absolute path is the data's final place: data built in the same command's output (as
``rfe demo`` builds data and run in one folder) are named where they will be, not in the
hidden folder being built.

A run records each data file it was trained beside (train, test, meta.json of a simulated
dataset) so that ``rfe evaluate`` and ``rfe reference`` find them from any working directory
(also after the run and its data were moved together), and refuse a file that changed.
"""

from __future__ import annotations

import os
from pathlib import Path

from rfe_pyro.data.campaign import campaign_changes, campaign_record
from rfe_pyro.data.csvfiles import COMPRESSIONS
from rfe_pyro.data.outputs import file_record, final_path, sha256_file
from rfe_pyro.data.validation import DataError

__all__ = ["record_data", "resolve_data", "cpu_capability", "DATASET_FILES"]

#: the files of a dataset folder, by role, in the order looked for (a split's CSV may be
#: compressed: ``train.csv.gz``)
DATASET_FILES = {**{split: (f"{split}.parquet", f"{split}.csv",
                            *(f"{split}.csv{c}" for c in COMPRESSIONS))
                    for split in ("train", "test")},
                 "meta": ("meta.json",)}


def cpu_capability() -> str:
    """The instruction set torch's CPU kernels run on here ("AVX2", "AVX512", "DEFAULT", ...;
    ``ATEN_CPU_CAPABILITY`` lowers it). Runs and datasets record it beside the versions: the
    same seed gives the same bytes on one capability, while another one rounds the same
    arithmetic differently (measured: a short run's weights differ between AVX2 and DEFAULT
    on one machine), so a byte comparison across machines must read it first."""
    import torch

    return str(torch.backends.cpu.get_cpu_capability())


def _entry(path: Path, run_dir: Path) -> dict:
    path = path.absolute()
    record = campaign_record(path) if path.is_dir() else file_record(path)
    return {"path": str(final_path(path)),
            "relative": os.path.relpath(path, run_dir.absolute()), **record}


def record_data(train_file: str | Path, run_dir: str | Path) -> dict:
    """Records of ``train_file`` and, when it lies in a dataset folder, of its test and meta
    files, or of a campaign's logs when it is a folder of them
    (:mod:`~rfe_pyro.data.campaign`); relative paths are taken from ``run_dir`` (the run's
    final place)."""
    train_file, run_dir = Path(train_file), Path(run_dir)
    files = {"train": _entry(train_file, run_dir)}
    if train_file.name in DATASET_FILES["train"]:
        for role in ("test", "meta"):
            for name in DATASET_FILES[role]:
                cand = train_file.parent / name
                if cand.is_file():
                    files[role] = _entry(cand, run_dir)
                    break
    return {"dir": str(final_path(train_file.absolute().parent)), "files": files}


def resolve_data(data: dict, run_dir: str | Path, role: str) -> Path | None:
    """The recorded file for ``role`` (train, test, meta), found by absolute path or by its
    place relative to the run, with its SHA-256 checked; None if the run records none.
    Raises :class:`DataError` when the file is gone or changed."""
    entry = data.get("files", {}).get(role)
    if entry is None:
        return None
    if "logs" in entry:
        return _resolve_campaign(entry, run_dir)
    changed = []
    for cand in (Path(entry["path"]), Path(run_dir) / entry["relative"]):
        if cand.is_file():
            if sha256_file(cand) == entry["sha256"]:
                return cand
            changed.append(cand)
    if changed:
        raise DataError(f"{changed[0]}: changed since the run was trained (SHA-256 differs "
                        f"from the run's record); give --data {changed[0].parent} to score it "
                        "anyway")
    raise DataError(f"{entry['path']}: the run's {role} data is gone (also not at "
                    f"{entry['relative']} beside the run); give --data")


def _resolve_campaign(entry: dict, run_dir: str | Path) -> Path:
    """The campaign folder a run recorded, found with the same logs (by absolute path or
    relative to the run). Raises :class:`DataError` naming the logs added, changed or gone."""
    changed = []
    for cand in (Path(entry["path"]), Path(run_dir) / entry["relative"]):
        if cand.is_dir():
            if not (diff := campaign_changes(entry["logs"], cand)):
                return cand
            changed.append((cand, diff))
    if changed:
        folder, diff = changed[0]
        more = f" and {len(diff) - 3} more" if len(diff) > 3 else ""
        raise DataError(f"{folder}: the campaign's logs changed since the run was trained "
                        f"({', '.join(diff[:3])}{more}); restore them, or train again")
    raise DataError(f"{entry['path']}: the run's campaign of logs is gone (also not at "
                    f"{entry['relative']} beside the run)")
