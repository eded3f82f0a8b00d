"""The tire-data schema and its loader: Parquet or CSV, ours or users', validated.

One row is one tire at one instant. Required columns (SI units):

========  ==========================================  ==========
column    meaning                                      unit
========  ==========================================  ==========
kappa     longitudinal slip ratio (measured)           -
alpha     slip angle, ISO-W (measured)                 rad
Fz        normal load (measured)                       N
Fx        longitudinal force, ISO-W (measured)         N
Fy        lateral force, ISO-W (measured)              N
========  ==========================================  ==========

Optional: ``Mz`` (N m), ``mu`` (ground-truth road friction: the LMUX = LMUY scale of the Magic
Formula, required for training labels and evaluation), ``run_id``, ``maneuver``, ``wheel``,
``t`` (s), ``vx`` (m/s) and the simulator's noise-free twins ``<name>_true``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from rfe_pyro.data.csvfiles import COMPRESSIONS, CSV_SUFFIXES, read_csv_strict
from rfe_pyro.data.schema import OPTIONAL_KEYS, OPTIONAL_NUMERIC, REQUIRED, TIME_UNITS
from rfe_pyro.data.units_line import check_declared_units, schema_units
from rfe_pyro.data.validation import (
    DataError,
    ValueFault,
    check_finite,
    check_gaps,
    check_positive,
    check_signs,
    check_units,
    gap_faults,
    require_columns,
    row_faults,
    row_number,
)
from rfe_pyro.data.wide import check_not_wide

__all__ = ["REQUIRED", "OPTIONAL_NUMERIC", "load_table", "validate_table", "value_faults",
           "map_columns", "parse_column_map", "index_as_columns", "times_as_seconds",
           "format_error", "is_log_name", "log_format", "log_stem", "UNREAD_COMPRESSIONS",
           "OTHER_FORMATS"]


def map_columns(df: pd.DataFrame, columns: Mapping[str, str] | None,
                source: str) -> pd.DataFrame:
    """``df`` with the file's columns renamed to the schema's by ``columns`` (schema name ->
    file column); a file column named with a leading minus sign (``alpha=-SA``) is negated,
    for a log whose axes have the other sign (:func:`~rfe_pyro.data.validation.check_signs`),
    unless the file has a column of that very name. Refuses a mapped column the file lacks
    and a mapping that would leave two columns of one name."""
    if not columns:
        return df
    names, negated = {}, []
    for k, v in columns.items():
        if v.startswith("-") and v not in df.columns:
            v = v[1:]
            negated.append(k)
        names[k] = v
    absent = [k for k, v in names.items() if v not in df.columns]
    if absent:
        raise DataError(f"{source}: mapped column(s) not in the file: "
                        + ", ".join(f"{k}={columns[k]}" for k in absent)
                        + f"; the file has {', '.join(map(repr, df.columns))}")
    clash = [k for k, v in names.items() if k in df.columns and k != v
             and k not in names.values()]
    if clash:
        raise DataError(f"{source}: column mapping {clash[0]}={columns[clash[0]]} would "
                        f"give two columns named {clash[0]!r} (the file has one already); "
                        f"drop that mapping or also map the existing {clash[0]!r} away")
    out = df.rename(columns={v: k for k, v in names.items()})
    for k in negated:
        values = pd.to_numeric(out[k], errors="coerce")
        if values.notna().sum() == out[k].notna().sum():  # else validation names the value
            out[k] = -values
    return out


#: the suffixes of compressed files that are not read (a CSV's .gz, .bz2, .xz and .zip are:
#: :data:`~rfe_pyro.data.csvfiles.COMPRESSIONS`)
UNREAD_COMPRESSIONS = (".zst", ".7z", ".rar", ".tgz")


#: the formats measured logs come in that are not read, by suffix, and how to give them
OTHER_FORMATS = {
    **dict.fromkeys((".mf4", ".mdf"), "an ASAM MDF measurement (CANape, INCA); export "
                    "its channels as CSV or Parquet, e.g. asammdf's MDF(path).to_dataframe()"
                    ".to_parquet('log.parquet')"),
    **dict.fromkeys((".xlsx", ".xlsm", ".xls", ".ods"), "a spreadsheet workbook; save the sheet "
                    "as CSV"),
    **dict.fromkeys((".feather", ".arrow", ".ipc"), "an Arrow (Feather) file; write it as "
                    "Parquet: pd.read_feather(path).to_parquet('log.parquet')"),
    **dict.fromkeys((".h5", ".hdf5", ".hdf"), "an HDF5 file; write the table as Parquet: "
                    "pd.read_hdf(path, key).to_parquet('log.parquet')"),
    ".mat": "a MATLAB file; write the table as CSV (writetable(T, 'log.csv')) or Parquet "
            "(parquetwrite)",
    ".json": "a JSON file; write the table as CSV or Parquet (pd.read_json(path).to_parquet("
             "'log.parquet'))",
    ".tdms": "a NI TDMS file; export its channels as CSV or Parquet (npTDMS: "
             "TdmsFile.read(path).as_dataframe().to_parquet('log.parquet'))",
}


def format_error(source: str, suffix: str) -> DataError:
    """The refusal of a file that is neither Parquet nor CSV, by its suffix (a format
    measured logs come in named, with the way to give it)."""
    if suffix in UNREAD_COMPRESSIONS:
        return DataError(f"{source}: a compressed file ({suffix}); decompress it and give the "
                         f".csv or .parquet inside (a CSV is read compressed as "
                         f"{', '.join(COMPRESSIONS)})")
    if suffix in OTHER_FORMATS:
        return DataError(f"{source}: {OTHER_FORMATS[suffix]} (logs are read as .parquet or "
                         ".csv)")
    return DataError(f"{source}: unknown format {suffix!r}; use .parquet or .csv (or a "
                     f"compressed .csv: {', '.join('.csv' + c for c in COMPRESSIONS)})")


def _last_suffixes(path: str | Path) -> tuple[str, str]:
    """The name's last suffix and the one before it, in lower case ("" where none)."""
    suffixes = [x.lower() for x in Path(path).suffixes]
    return (suffixes[-1] if suffixes else "", suffixes[-2] if len(suffixes) > 1 else "")


def is_log_name(path: str | Path) -> bool:
    """Whether ``path`` is named as a log that is read (:func:`log_format`'s rule, by the name
    alone: a folder's other files are passed over unopened)."""
    last, inner = _last_suffixes(path)
    return last in (".parquet", *CSV_SUFFIXES) or (last in COMPRESSIONS
                                                  and inner not in (".parquet", ".tar"))


def log_format(path: str | Path) -> str:
    """"parquet" or "csv", the format of the log at ``path`` by its name: ``.parquet``;
    ``.csv`` or ``.txt``, or a CSV compressed (``log.csv.gz``; any name before a
    compression's suffix but a Parquet file's or a tar archive's, which are refused)."""
    last, inner = _last_suffixes(path)
    if is_log_name(path):
        return "parquet" if last == ".parquet" else "csv"
    if last in COMPRESSIONS and inner == ".parquet":
        raise DataError(f"{path}: a Parquet file compressed again ({last}); decompress "
                        "it and give the .parquet (Parquet compresses its own columns)")
    if last in COMPRESSIONS:  # a tar archive
        raise DataError(f"{path}: a tar archive; extract the log from it and give that")
    if Path(path).is_file() and _head(path).startswith(b"MDF     "):  # MDF 3's .dat, too
        last = ".mdf"
    raise format_error(str(path), last)


def _head(path: str | Path) -> bytes:
    with open(path, "rb") as f:
        return f.read(8)


def log_stem(path: str | Path) -> str:
    """A log's name without its format's suffixes (``run3`` of ``run3.csv.gz``), for the
    outputs named after it."""
    name = Path(path).name
    for suffixes in (tuple(COMPRESSIONS), (".parquet", *CSV_SUFFIXES)):
        low = name.lower()
        cut = next((x for x in suffixes if low.endswith(x) and len(low) > len(x)), None)
        if cut:
            name = name[: -len(cut)]
    return name


def index_as_columns(df: pd.DataFrame) -> pd.DataFrame:
    """``df`` with its named index levels as columns: a frame written by
    ``df.set_index("t").to_parquet(...)`` reads back with ``t`` (or ``run_id`` and
    ``wheel``) in its index, where the schema's columns would miss it. A level named as one
    of the columns stays in the index (the column holds it)."""
    names = [n for n in df.index.names if n is not None and n not in df.columns]
    return df.reset_index(level=names) if names else df


def times_as_seconds(df: pd.DataFrame, source: str, time_unit: str = "s",
                     rows: np.ndarray | None = None, strict: bool = True) -> pd.DataFrame:
    """``df`` with a ``t`` of datetimes (datetime64, in any time zone, or ISO 8601 text as
    loggers write it: ``2026-05-01T12:00:00.010``, read as UTC where it names no zone) as
    float64 seconds since 1970-01-01 UTC, and of durations (timedelta64) as float64
    seconds; other tables as they are. Such a t carries its own unit, so a ``time_unit``
    other than "s" is refused (before: datetimes were read as their nanoseconds, and the
    step check advised a unit that was wrong). A text value of such a column that is no
    date and time is refused naming its row (``rows``: the file's rows of ``df``'s), or
    with ``strict`` False read as NaN (a row to skip)."""
    if "t" not in df.columns:
        return df
    t = df["t"]
    if pd.api.types.is_datetime64_any_dtype(t):
        seconds = _epoch_seconds(t)
    elif pd.api.types.is_timedelta64_dtype(t):
        seconds = t.dt.total_seconds()
    elif (t.dtype == object or pd.api.types.is_string_dtype(t)) and _iso_text(t):
        parsed = pd.to_datetime(t, format="ISO8601", utc=True, errors="coerce")
        bad = np.flatnonzero((parsed.isna() & t.notna()).to_numpy())
        if strict and bad.size:
            raise ValueFault(f"{source}, row {row_number(rows, bad[0])}, column 't': value "
                             f"{t.iloc[bad[0]]!r} is not a date and time as the column's "
                             f"first ({t.dropna().iloc[0]!r}) is")
        seconds = _epoch_seconds(parsed)
    else:
        return df
    if time_unit != "s":
        raise DataError(f"{source}, column 't': holds datetimes or durations, which carry "
                        f"their own unit; drop time_unit={time_unit!r} (CLI: --time-unit)")
    return df.assign(t=seconds.astype(np.float64))


def _epoch_seconds(t: pd.Series) -> pd.Series:
    """Datetimes as seconds since 1970-01-01 UTC (NaT as NaN)."""
    if t.dt.tz is not None:
        t = t.dt.tz_convert("UTC").dt.tz_localize(None)
    return (t - pd.Timestamp(0)).dt.total_seconds()


def _iso_text(t: pd.Series) -> bool:
    """Whether a column of text holds ISO 8601 datetimes: its first value is one (and not a
    number written as text)."""
    first = t.dropna()
    if not len(first) or not isinstance(v := first.iloc[0], str):
        return False
    try:
        float(v.replace(",", "."))
        return False
    except ValueError:
        pass
    try:
        pd.to_datetime(v, format="ISO8601")
    except (ValueError, TypeError):
        return False
    return True


def parse_column_map(spec: str | None) -> dict[str, str]:
    """Parse ``"kappa=SR,alpha=-SA"`` (schema name = file column, a minus sign negating it)
    into a dict."""
    if not spec:
        return {}
    out: dict[str, str] = {}
    for item in spec.split(","):
        if "=" not in item:
            raise DataError(f"column mapping {item!r} must look like name=COLUMN")
        k, v = (s.strip() for s in item.split("=", 1))
        if not k or not v.lstrip("-"):
            raise DataError(f"column mapping {item!r} must look like name=COLUMN")
        out[k] = v
    return out


def _value_columns(df: pd.DataFrame, mu_gaps: bool = False) -> tuple[list[str], list[str]]:
    """The columns whose values must be finite numbers, and those also above zero (with
    ``mu_gaps`` neither holds ``mu``, whose missing values are gaps)."""
    gap = ("mu",) if mu_gaps else ()
    return ([c for c in (*REQUIRED, *OPTIONAL_NUMERIC) if c in df.columns and c not in gap],
            [c for c in ("Fz", "mu") if c in df.columns and c not in gap])


def value_faults(df: pd.DataFrame, mu_gaps: bool = False) -> dict[str, np.ndarray]:
    """The rows :func:`validate_table` would refuse for their values, per fault (a logger's
    dropouts, a lifted wheel's load of 0): :func:`~rfe_pyro.data.validation.row_faults`
    (with ``mu_gaps`` a missing ``mu`` is none: :func:`~rfe_pyro.data.validation.gap_faults`)."""
    found = row_faults(df, *_value_columns(df, mu_gaps))
    if mu_gaps and "mu" in df.columns:
        found |= gap_faults(df, "mu")
    return found


def validate_table(df: pd.DataFrame, source: str, require: Sequence[str] = REQUIRED,
                   alpha_unit: str = "rad", rows: np.ndarray | None = None, *,
                   time_unit: str = "s", mu_gaps: bool = False) -> pd.DataFrame:
    """Check a table in the schema and return it with float64 numeric columns.

    Refuses: an empty table, missing columns, NaN or inf, Fz <= 0, slip angles that look
    like degrees (unless ``alpha_unit="deg"``, which converts them), slip ratios that look
    like percent, loads in kN and friction outside (0, 2] (:func:`check_units`, which uses
    the tire's slip stiffness, not only thresholds), and slips and forces whose signs say
    that the log's axes are not ISO-W (:func:`check_signs`). ``rows``: the file's 1-based
    data rows of ``df``'s rows, named in the errors, where ``df`` is a part of a file.
    ``time_unit``: the unit of ``t`` (:data:`~rfe_pyro.data.schema.TIME_UNITS`), which
    the table returned has in seconds (where the fusion reads it, its step is checked:
    :func:`~rfe_pyro.data.validation.check_time_step`). ``mu_gaps``: a missing ``mu`` is a
    row without its reference friction, not a fault (a log to estimate, whose ``mu`` only
    scores the estimates; its other values are checked as ever).
    """
    if alpha_unit not in ("rad", "deg"):
        raise DataError(f"alpha unit must be 'rad' or 'deg', got {alpha_unit!r}")
    if time_unit not in TIME_UNITS:
        raise DataError(f"time unit must be one of {', '.join(TIME_UNITS)}, got {time_unit!r}")
    if len(df) == 0:
        raise DataError(f"{source}: the table is empty (no data rows)")
    require_columns(df, require, source, mapping_flag="--columns", optional=OPTIONAL_KEYS)
    df = times_as_seconds(df, source, time_unit)
    numeric, positive = _value_columns(df, mu_gaps)
    check_finite(df, numeric, source, rows)
    check_positive(df, positive, source, rows)
    if mu_gaps and "mu" in df.columns:
        check_gaps(df, "mu", source, rows)
        numeric = [*numeric, "mu"]
    df = df.copy()
    dtypes = df.dtypes  # one lookup: each column's costs a real-time call's time
    for c in numeric:
        if dtypes[c] != np.float64:  # (a float64 column as it is: the same values)
            df[c] = pd.to_numeric(df[c]).astype(np.float64)
    if "t" in df.columns and time_unit != "s":
        df["t"] = df["t"] * TIME_UNITS[time_unit]
    if alpha_unit == "deg":
        df["alpha"] = np.deg2rad(df["alpha"])
        if "alpha_true" in df.columns:
            df["alpha_true"] = np.deg2rad(df["alpha_true"])
    if "alpha" in df.columns:
        big = np.flatnonzero(df["alpha"].abs().to_numpy() > math.pi / 2)
        if big.size:
            raise DataError(
                f"{source}, row {row_number(rows, big[0])}, column 'alpha': slip angle "
                f"{df['alpha'].iloc[big[0]]:g} exceeds pi/2 rad; the column looks like "
                "degrees. Convert it (alpha_rad = alpha_deg * pi / 180) or load with "
                "alpha_unit='deg' "
                "(CLI: --alpha-unit deg)."
            )
    if "kappa" in df.columns:
        big = np.flatnonzero(df["kappa"].abs().to_numpy() > 5.0)
        if big.size:
            raise DataError(
                f"{source}, row {row_number(rows, big[0])}, column 'kappa': slip ratio "
                f"{df['kappa'].iloc[big[0]]:g} exceeds 5; the column looks like percent. "
                "Divide it by 100."
            )
    check_units(df, source, rows)
    check_signs(df, source)
    return df


def load_table(path: str | Path, columns: Mapping[str, str] | None = None,
               require: Sequence[str] = REQUIRED, alpha_unit: str = "rad",
               time_unit: str = "s", mu_gaps: bool = False) -> pd.DataFrame:
    """Read a Parquet or CSV file into the schema, renaming ``columns`` (schema -> file);
    a CSV in its own encoding, separator and decimal mark
    (:func:`~rfe_pyro.data.csvfiles.sniff_csv`), compressed or not (:func:`log_format`),
    its line of units, if any, checked against ``alpha_unit`` and ``time_unit``
    (:mod:`~rfe_pyro.data.units_line`); ``t`` from ``time_unit`` into seconds.

    Raises :class:`~rfe_pyro.validation.DataError` naming the file, row and column.
    """
    path = Path(path)
    source = str(path)
    if not path.exists():
        raise DataError(f"{source}: no such file")
    try:
        if log_format(path) == "parquet":
            df = index_as_columns(pd.read_parquet(path)).reset_index(drop=True)
        else:
            df = read_csv_strict(path, source)
    except pd.errors.EmptyDataError:
        raise DataError(f"{source}: the file is empty") from None
    except (OSError, ValueError, pd.errors.ParserError) as exc:
        if isinstance(exc, DataError):
            raise
        raise DataError(f"{source}: cannot read: {exc}") from None
    check_not_wide(list(df.columns), require, columns, source)
    declared = schema_units(df.attrs.get("csv", {}).get("units", {}), columns, require)
    check_declared_units(declared, source, alpha_unit, time_unit)
    df = map_columns(df, columns, source)
    return validate_table(df, source, require=require, alpha_unit=alpha_unit,
                          time_unit=time_unit, mu_gaps=mu_gaps)
