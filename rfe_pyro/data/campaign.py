"""A campaign: a folder of measured logs, each log a run (or its own runs), read as one
training table.

A test campaign is logged as one file per test (a surface, a manoeuvre, a day). ``rfe
train LOGS/`` reads each ``.parquet`` or ``.csv`` log of the folder (compressed ones too,
not its subfolders') as :func:`~rfe_pyro.data.io.load_table` reads a training file; a log's
rows are the run named by the log (``wet-2.csv.gz``: run ``wet-2``), or, where the log has
its own ``run_id`` column, the runs ``wet-2:3`` and so on, so validation holds out whole
tests. The run records the campaign by :func:`campaign_record`: every log's name and
SHA-256, so that what reads the training rows again (``--resume``, the training rows
``rfe estimate`` recognizes, ``rfe fusion-fit``) finds the same logs, and a log added,
changed or gone is named (:func:`campaign_changes`).
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from pathlib import Path

import pandas as pd

from rfe_pyro.data.io import (
    OTHER_FORMATS,
    UNREAD_COMPRESSIONS,
    is_log_name,
    load_table,
    log_stem,
)
from rfe_pyro.data.logs import iter_log_chunks
from rfe_pyro.data.outputs import sha256_file
from rfe_pyro.data.validation import DataError
from rfe_pyro.data.wide import WheelColumns

__all__ = ["folder_logs", "no_logs_reason", "read_campaign",
           "load_training", "campaign_record", "campaign_changes"]

#: a wide training log's rows read at a time (a row per wheel; the table is whole after)
_WIDE_CHUNK_ROWS = 1 << 20


def folder_logs(folder: str | Path) -> list[Path]:
    """The logs of ``folder`` that are read: its ``.parquet`` and ``.csv`` files (compressed
    ones too), in name order; not its subfolders'."""
    return sorted(f for f in Path(folder).iterdir() if f.is_file() and is_log_name(f))


def no_logs_reason(folder: str | Path) -> str:
    """Why a folder without logs has none, where its files tell (" (it holds ...)"), or ""."""
    files = [f for f in Path(folder).iterdir() if f.is_file()]
    packed = sorted(f.name for f in files if f.suffix.lower() in UNREAD_COMPRESSIONS)
    if packed:
        return (f" (it holds {len(packed)} compressed file(s) not read, {packed[0]}: "
                "decompress them)")
    other = sorted(f for f in files if f.suffix.lower() in OTHER_FORMATS)
    if other:
        return (f" (it holds {len(other)} file(s) of other formats, {other[0].name}: "
                f"{OTHER_FORMATS[other[0].suffix.lower()]})")
    return ""


def read_campaign(folder: str | Path, columns: Mapping[str, str] | None,
                  require: Sequence[str], alpha_unit: str = "rad", time_unit: str = "s",
                  wheel_columns: WheelColumns | None = None) -> pd.DataFrame:
    """The logs of ``folder`` as one training table: each read as a training file is (rows
    without ``mu`` are unlabelled rows), its rows the run named by the log without its
    suffixes (:func:`~rfe_pyro.data.io.log_stem`, as ``rfe estimate`` names its outputs),
    or ``name:run`` for the runs of a log with its own ``run_id``; the required columns, the
    run and the columns every log has (``wheel_columns``: logs with a column per wheel, read
    a row per wheel). Raises :class:`DataError` naming the folder or the log."""
    folder = Path(folder)
    logs = folder_logs(folder)
    if not logs:
        raise DataError(f"{folder}: holds no .parquet or .csv log{no_logs_reason(folder)}")
    names: dict[str, Path] = {}
    tables = []
    own_require = tuple(c for c in require if c != "run_id")  # the campaign names the runs
    for log in logs:
        name = log_stem(log)
        if name in names:
            raise DataError(f"{folder}: two logs are run {name!r} ({names[name].name} and "
                            f"{log.name}); rename one, each log is a run of its own")
        names[name] = log
        df = load_training(log, columns, own_require, alpha_unit, time_unit, wheel_columns)
        own = df["run_id"].astype(str) if "run_id" in df else None
        df = df.assign(run_id=name if own is None else name + ":" + own)
        tables.append(df)
    common = [c for c in tables[0].columns if all(c in t.columns for t in tables[1:])]
    return pd.concat([t[common] for t in tables], ignore_index=True)


def load_training(src: str | Path, columns: Mapping[str, str] | None,
                  require: Sequence[str], alpha_unit: str = "rad", time_unit: str = "s",
                  wheel_columns: WheelColumns | None = None) -> pd.DataFrame:
    """A training source read as ``rfe train`` reads it: one file, or a campaign's folder
    of logs (:func:`read_campaign`); a row without ``mu`` is an unlabelled row. With
    ``wheel_columns`` a log with a column per wheel is read a row per wheel (as ``rfe
    estimate`` reads it, :func:`~rfe_pyro.data.logs.iter_log_chunks`, every row checked)."""
    if Path(src).is_dir():
        return read_campaign(src, columns, require, alpha_unit, time_unit, wheel_columns)
    if wheel_columns is None:
        return load_table(src, columns, require, alpha_unit, time_unit, mu_gaps=True)
    chunks = iter_log_chunks(src, _WIDE_CHUNK_ROWS, tuple(require), alpha_unit, columns,
                             time_unit=time_unit, wheel_columns=wheel_columns, mu_gaps=True)
    return pd.concat([c.rows for c in chunks], ignore_index=True)


def campaign_record(folder: str | Path) -> dict:
    """The campaign's logs by name with their SHA-256, and one SHA-256 over them (what a
    run records as its training data's, so a log added, changed or gone is seen)."""
    files = folder_logs(folder)
    logs = _log_hashes(files)
    return {"sha256": _digest(logs), "bytes": sum(f.stat().st_size for f in files),
            "logs": logs}


def _log_hashes(files: list[Path]) -> dict[str, str]:
    return {f.name: sha256_file(f) for f in files}


def _digest(logs: Mapping[str, str]) -> str:
    lines = "".join(f"{name}\t{sha}\n" for name, sha in sorted(logs.items()))
    return hashlib.sha256(lines.encode()).hexdigest()


def campaign_changes(recorded: Mapping[str, str], folder: str | Path) -> list[str]:
    """What differs between the logs a run recorded and those of ``folder`` now, one phrase
    each (``"wet-2.csv changed"``, ``"dry-9.csv added"``, ``"ice-1.csv gone"``); empty when
    they are the same."""
    now = _log_hashes(folder_logs(folder))
    return ([f"{n} changed" for n in sorted(recorded) if n in now and now[n] != recorded[n]]
            + [f"{n} added" for n in sorted(now) if n not in recorded]
            + [f"{n} gone" for n in sorted(recorded) if n not in now])
