"""Measurement logs read in chunks, each validated like a whole table, so that a log of any
length is read in bounded memory; rows whose values no estimate can use may be left out of
each chunk and counted instead of refused (``rfe estimate --invalid-rows skip``)."""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from rfe_pyro.data.csvfiles import (
    CsvFormat,
    check_csv_header,
    check_marks,
    csv_rows,
    frame_names,
    open_bytes,
    open_text,
    sniff_csv,
    undecodable,
)
from rfe_pyro.data.io import (
    index_as_columns,
    log_format,
    map_columns,
    times_as_seconds,
    validate_table,
    value_faults,
)
from rfe_pyro.data.units_line import check_declared_units, melted_units, schema_units
from rfe_pyro.data.validation import DataError, check_named, unnamed_faults
from rfe_pyro.data.wide import (
    WheelColumns,
    WheelPlan,
    WheelRows,
    check_not_wide,
    melt_wheels,
    wheel_plan,
)

__all__ = ["LogChunk", "iter_log_chunks", "iter_log", "validated_chunk"]


@dataclass(frozen=True)
class LogChunk:
    """One chunk of a log: ``rows``, its rows with usable values, validated (float64
    numeric columns, alpha in rad); ``valid``, which of the chunk's rows they are;
    ``raw``, the whole chunk as read (schema names); ``faults``, the skipped rows per
    fault (empty unless rows are skipped); ``csv``, the CSV's encoding, separator and
    decimal mark (None for Parquet)."""

    rows: pd.DataFrame
    valid: np.ndarray
    raw: pd.DataFrame
    faults: dict[str, int]
    csv: CsvFormat | None = None


def iter_log_chunks(path: str | Path, chunk_rows: int, require: tuple[str, ...],
                    alpha_unit: str = "rad", columns: Mapping[str, str] | None = None,
                    skip_invalid: bool = False, time_unit: str = "s",
                    wheel_columns: WheelColumns | None = None, named: tuple[str, ...] = (),
                    mu_gaps: bool = False) -> Iterator[LogChunk]:
    """Validated chunks of a Parquet or CSV log, each checked like a whole table (columns
    after renaming ``columns``, schema name -> log column; finite values; units); errors
    name the file and the file's own data row. A CSV is read in its own encoding,
    separator and decimal mark (:func:`~rfe_pyro.data.csvfiles.sniff_csv`), compressed or
    not (:func:`~rfe_pyro.data.io.log_format`). ``skip_invalid``:
    rows whose values no estimate can use (:func:`~rfe_pyro.data.io.value_faults`) are left
    out of each chunk's ``rows`` and counted, not refused. ``time_unit``: the unit of ``t``,
    which ``rows`` has in seconds. ``wheel_columns``: the layout of a log with a column per
    wheel (:mod:`~rfe_pyro.data.wide`), whose rows are read a row per wheel (``raw`` and
    ``valid`` too; ``chunk_rows`` then counts those rows, so a chunk reads
    ``chunk_rows // wheels`` of the file's rows); without it, a log that lacks the schema's
    columns but has them per wheel is refused with the layout named. ``named``: columns
    every row needs a value in, where the log has them (the fusion's sequence keys).
    ``mu_gaps``: rows without the reference ``mu`` are read (a log to estimate), not refused
    (:func:`~rfe_pyro.data.io.validate_table`)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such file")
    fmt = None
    if log_format(path) == "csv":
        fmt = sniff_csv(path)
        _check_csv_header(path, fmt)
    start, plan = 0, None
    if wheel_columns is not None:  # a chunk of about chunk_rows tires, as a long log's
        chunk_rows = max(1, chunk_rows // len(wheel_columns.wheels))
    with _reader(path, chunk_rows, fmt) as batches:  # closed also when a chunk is refused
        try:
            for df in batches:
                if fmt is not None:
                    check_marks(df, fmt, str(path), start + 1)
                numbers = start + 1 + np.arange(len(df))  # the file's data rows
                file_rows = len(df)
                if wheel_columns is not None:
                    plan = plan or wheel_plan(list(df.columns), wheel_columns, str(path))
                    df, numbers = melt_wheels(df, plan), WheelRows(numbers, plan.layout.wheels)
                elif start == 0:
                    check_not_wide(df.columns, require, columns, str(path))
                if start == 0:
                    _check_units(fmt, plan, columns, require, path, alpha_unit, time_unit)
                raw = map_columns(df, columns, str(path)).reset_index(drop=True)
                chunk = validated_chunk(raw, str(path), require, alpha_unit, numbers,
                                        skip_invalid, time_unit, fmt, named, mu_gaps)
                start += file_rows
                yield chunk
        except pd.errors.ParserError as exc:
            raise DataError(f"{path}: {exc}") from None
    if start == 0:
        raise DataError(f"{path}: the log has no data rows")


def _check_units(fmt: CsvFormat | None, plan: WheelPlan | None,
                 columns: Mapping[str, str] | None, require: tuple[str, ...], path: Path,
                 alpha_unit: str, time_unit: str) -> None:
    """Refuse a log whose line of units, or a mapped column's name, disagrees with the units
    it is read in (:func:`~rfe_pyro.data.units_line.check_declared_units`), by the names its
    rows are read under (a quantity per wheel's: :func:`~rfe_pyro.data.units_line.melted_units`)."""
    units = dict(fmt.units) if fmt is not None else {}
    if plan is not None:
        units = melted_units(units, plan, str(path))
    check_declared_units(schema_units(units, columns, require), str(path), alpha_unit,
                         time_unit)


def validated_chunk(raw: pd.DataFrame, source: str, require: tuple[str, ...],
                    alpha_unit: str = "rad", numbers: np.ndarray | None = None,
                    skip_invalid: bool = False, time_unit: str = "s",
                    fmt: CsvFormat | None = None, named: tuple[str, ...] = (),
                    mu_gaps: bool = False) -> LogChunk:
    """One chunk of a log (``raw``, schema names, a fresh index) checked like a whole table
    (:func:`~rfe_pyro.data.io.validate_table`; ``numbers`` the file's rows of its rows,
    named in errors), every row with a value in the columns of ``named`` that it has (the
    fusion's sequence keys: a row of no sequence has no filter to answer it), with
    ``skip_invalid`` its rows whose values no estimate can use left out of ``rows`` and
    counted instead of refused; with ``mu_gaps`` a row without its reference ``mu`` is
    usable."""
    # before its values are judged: a skipped row's time that is none is NaN
    raw = times_as_seconds(raw, source, time_unit, numbers, strict=not skip_invalid)
    valid, faults = np.ones(len(raw), dtype=bool), {}
    if not skip_invalid:
        check_named(raw, named, source, numbers)
    elif len(raw):
        found = value_faults(raw, mu_gaps) | unnamed_faults(raw, named)
        if found:
            valid = ~np.logical_or.reduce(list(found.values()))
            faults = {k: int(v.sum()) for k, v in found.items()}
    rows = raw.iloc[:0]
    if valid.all():  # no copy where every row is usable
        rows = validate_table(raw, source, require, alpha_unit, numbers, time_unit=time_unit,
                              mu_gaps=mu_gaps)
    elif valid.any():
        rows = validate_table(raw[valid], source, require, alpha_unit,
                              None if numbers is None else numbers[valid],
                              time_unit=time_unit, mu_gaps=mu_gaps).reset_index(drop=True)
    return LogChunk(rows, valid, raw, faults, fmt)


def iter_log(path: str | Path, chunk_rows: int, require: tuple[str, ...],
             alpha_unit: str = "rad", columns: Mapping[str, str] | None = None,
             ) -> Iterator[pd.DataFrame]:
    """The validated chunks of :func:`iter_log_chunks`, every row required to be usable."""
    for chunk in iter_log_chunks(path, chunk_rows, require, alpha_unit, columns):
        yield chunk.rows


@contextmanager
def _reader(path: Path, chunk_rows: int, fmt: CsvFormat | None,
            ) -> Iterator[Iterator[pd.DataFrame]]:
    if fmt is None:
        import pyarrow.parquet as pq

        try:
            f = pq.ParquetFile(path)
        except Exception as exc:  # noqa: BLE001 - any reader failure is a bad file
            raise DataError(f"{path}: cannot read as Parquet: {exc}") from None
        try:
            yield (index_as_columns(b.to_pandas()) for b in f.iter_batches(chunk_rows))
        finally:
            f.close()
    else:
        try:  # pandas decodes a buffer ahead: on opening, or at any chunk
            with open_bytes(path, fmt.compression) as f, \
                    pd.read_csv(f, chunksize=chunk_rows, **fmt.reader_options()) as r:
                yield (frame_names(chunk) for chunk in r)
        except UnicodeDecodeError as exc:
            raise undecodable(str(path), fmt, exc) from None


def _check_csv_header(path: Path, fmt: CsvFormat) -> None:
    with open_text(path, fmt) as f:
        check_csv_header(next(csv_rows(f, fmt), None), str(path), fmt.skip + 1)
