"""Input validation for tables of tire data, with errors that name file, row and column."""

from __future__ import annotations

import math
import os
import re
import shlex
import tempfile
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pandas as pd

from rfe_pyro.data.outputs import ordinary_mode
from rfe_pyro.data.schema import OPTIONAL_KEYS

__all__ = ["DataError", "ValueFault", "require_columns", "unmapped_look_alikes", "check_finite",
           "check_positive",
           "check_gaps", "gap_faults", "force_share", "row_faults", "row_number",
           "unnamed_faults", "check_named", "atomic_path",
           "DECIMAL_COMMA", "check_units",
           "check_time_step", "check_time_order", "check_time_repeats", "source_diffs",
           "TIME_STEP_MAX", "check_signs",
           "sign_agreement", "slip_stiffness",
           "has_section", "write_section", "FORCE_SIGNS", "AXES"]

#: a number written with a decimal comma (``0,25``, ``-1,5e3``), which a comma-separated
#: file cannot hold unquoted (:mod:`rfe_pyro.data.csvfiles` reads it where the separator is
#: another)
DECIMAL_COMMA = re.compile(r"^\s*[+-]?(?:\d+,\d*|,\d+)(?:[eE][+-]?\d+)?\s*$")
#: the friction labels a tire-road pair can have (Magic Formula LMUX = LMUY scale)
MU_RANGE = (0.0, 2.0)
#: a passenger-car or truck tire's normal load is kilonewtons; a median below this, in N,
#: means the column is in kN
FZ_MIN_MEDIAN_N = 100.0
#: normalized slip stiffnesses (F / (Fz * slip)) are about 10-30 per unit slip ratio and
#: 8-25 per radian; in percent or degrees they come out 100x or 57x smaller. Measured on
#: simulated logs of single friction levels 0.1-1.0, the slope over the linear region falls
#: to about 1 on ice (noise and saturation), so a refusal needs the slope confidently
#: (4 standard errors) below this
STIFFNESS_MIN = {"kappa": 0.5, "alpha": 0.5}
#: the largest force over the load (99th percentile of |F| / Fz) below which a slip stiffness
#: too small for its units is read as that force in kN, not as its slip in percent or
#: degrees: the demo's simulated test runs (friction 0.1-0.8, braking to turning) reach
#: 0.33-0.87 in Fx and 0.09-0.72 in Fy in N, so 0.0001-0.0009 in kN
FORCE_SHARE_KN = 0.01
#: the share of rows with the smallest nonzero |slip| taken as the linear region
LINEAR_QUANTILE = 0.25
#: the axes of the project's Magic Formula (ISO-W, as MFeval's and a .tir file's): the force
#: each slip drives and its sign beside the slip's (Fx with kappa, Fy against alpha). A slip
#: beyond :data:`SIGN_SLIP_MIN` gives its force that sign at every friction, before and past
#: the peak (the force's slope turns there, never its sign)
FORCE_SIGNS = {"kappa": ("Fx", 1.0), "alpha": ("Fy", -1.0)}
#: the same in words, for what a table's reader cannot check (an exported estimator's inputs)
AXES = ("ISO-W (MFeval's, a .tir file's): beyond small slips Fx has the sign of kappa and Fy "
        "the sign opposite to alpha")
#: |slip| (2 % slip, 0.02 rad) beyond which force noise and the curves' shifts cannot turn a
#: force's sign: on simulated logs (both friction modes, two tires, the trailer), per wheel
#: and single road, 90-100 % of such rows have the convention's sign (the rest force noise on
#: ice), so a log whose axes have the other sign shows 0-10 % (benchmarks/axes_check.py)
SIGN_SLIP_MIN = 0.02
#: the fewest such rows that can tell, and the share below which the axes are the other way
SIGN_ROWS_MIN = 50
SIGN_AGREE_MIN = 0.5


class DataError(ValueError):
    """Bad input data; the message names the file, and the row and column when known."""


def _where(source: str, row: int | None = None, column: str | None = None) -> str:
    parts = [source]
    if row is not None:
        parts.append(f"row {row}")  # 1-based data row, header excluded
    if column is not None:
        parts.append(f"column {column!r}")
    return ", ".join(parts)


def require_columns(df: pd.DataFrame, columns: Iterable[str], source: str,
                    mapping_flag: str | None = None, optional: Iterable[str] = ()) -> None:
    """Fail naming every missing column and what the file has instead; with
    ``mapping_flag`` (the option that renames a file's columns) also the mapping that would
    supply them (a file column of the same name but for case or a unit suffix, or of a name
    loggers give it: :data:`_SYNONYMS`), with the columns of ``optional`` that the file
    has under such a name (:func:`unmapped_look_alikes`: the fix maps them too, or its next
    run would be fused without them), and ``--alpha-unit deg`` where the slip angle's
    look-alike says degrees (``--time-unit`` where the time's says ms or us), in the
    option's form and in Python's (``columns=``, ``alpha_unit=``, as ``EstimateConfig`` and
    ``load_table`` take them)."""
    missing = [c for c in columns if c not in df.columns]
    if missing:
        fix = ""
        if mapping_flag:
            found = {c: _look_alike(c, df.columns) or "NAME" for c in missing}
            found |= unmapped_look_alikes(df.columns, optional)
            spec = ",".join(f"{c}={v}" for c, v in found.items())
            fix = f"; map the file's own names with {mapping_flag} {shlex.quote(spec)}"
            # the same fix for a library caller (OnlineEstimator, load_table, EstimateConfig)
            python = f"columns={found!r}"
            for flag, unit in _unit_fixes(found):
                fix += f" --{flag.replace('_', '-')} {unit}"
                python += f", {flag}={unit!r}"
            fix += f" (in Python: {python})"
        raise DataError(
            f"{source}: missing column(s) {', '.join(map(repr, missing))}; "
            f"the file has {', '.join(map(repr, df.columns)) or 'no columns'}{fix}"
        )


def _unit_fixes(found: dict[str, str]) -> list[tuple[str, str]]:
    """The unit settings a mapping's file columns say they need: (setting, unit)."""
    out = []
    if "alpha" in found and _unit(found["alpha"]) == "deg":
        out.append(("alpha_unit", "deg"))
    if "t" in found and _unit(found["t"]) in ("ms", "us"):
        out.append(("time_unit", _unit(found["t"])))
    return out


def unmapped_look_alikes(columns: Iterable[object], names: Iterable[str] = OPTIONAL_KEYS,
                         ) -> dict[str, str]:
    """The columns of ``names`` that ``columns`` lacks but has one look-alike of (``'Time'``
    for ``t``, ``'Wheel'`` for ``wheel``: :func:`_look_alike`), each with that column: a log
    read so is fused without its time or its wheels and not scored without its ``mu``."""
    have = [str(c) for c in columns]
    out = {}
    for name in names:
        if name not in have and (alike := _look_alike(name, have)) is not None:
            out[name] = alike
    return out


#: a column name with a unit a logger may append ("Fz_N", "alpha [rad]", "t(s)")
_WITH_UNIT = re.compile(r"^(?P<base>.+?)(?:[ _]+[\[(]?(?P<u1>n|kn|nm|rad|deg|s|ms|us|mps|pct)"
                        r"[\])]?|\s*[\[(](?P<u2>n|kn|nm|rad|deg|s|ms|us|mps|pct|-)[\])])$",
                        re.IGNORECASE)
#: the names loggers and test rigs give the schema's columns, compared without case, spaces,
#: "_", "-", "." and a unit suffix (a refusal names the file's column in its --columns fix)
_SYNONYMS = {
    "kappa": ("slipratio", "longitudinalslip", "longslip", "sr", "sx"),
    "alpha": ("slipangle", "sa"),
    "Fz": ("normalload", "verticalload", "wheelload", "normalforce", "verticalforce"),
    "Fx": ("longitudinalforce", "longforce"),
    "Fy": ("lateralforce", "latforce", "sideforce", "corneringforce"),
    "Mz": ("aligningmoment", "aligningtorque", "selfaligningtorque"),
    "t": ("time", "timestamp", "times"),
    "wheel": ("wheelid", "wheelname", "wheelpos", "wheelposition", "corner"),
    "run_id": ("run", "runid", "runnumber", "runno", "testid", "testrun"),
    "mu": ("friction", "frictioncoefficient", "muref", "mureference", "roadfriction"),
}


def _unit(column: str) -> str | None:
    """The unit suffix of a column name, lower case, or None."""
    m = _WITH_UNIT.match(column)
    return None if m is None else (m.group("u1") or m.group("u2")).lower()


def _look_alike(name: str, have: Iterable[object]) -> str | None:
    """The one file column that is ``name`` but for case or a unit suffix, or one of the
    names loggers give it, else None."""
    def key(column: str) -> str:
        m = _WITH_UNIT.match(column)
        return re.sub(r"[\s_.\-]", "", m.group("base") if m else column).lower()

    names = {name.lower(), *_SYNONYMS.get(name, ())}
    hits = [str(c) for c in have if key(str(c)) in names]
    return hits[0] if len(hits) == 1 else None


class ValueFault(DataError):
    """A row whose value no estimate can use (not a finite number, a load or friction not
    above zero): the faults :func:`row_faults` finds, which a log's reader may skip."""


def row_number(rows: np.ndarray | None, i: int) -> int | str:
    """The file's 1-based data row of a table's ``i``-th row: ``rows[i]`` where the table
    is a part of the file (a chunk, the rows kept), else ``i + 1``; a label where ``rows``
    gives one (a log with a column per wheel: ``"12, wheel FL"``)."""
    if rows is None:
        return i + 1
    row = rows[i]
    return row if isinstance(row, str) else int(row)


def _values(df: pd.DataFrame, column: str) -> np.ndarray:
    col = df[column]
    if isinstance(col.dtype, np.dtype) and col.dtype.kind == "f":  # numbers already: the
        return col.to_numpy(dtype=float)  # same values, without to_numeric's cost per call
    return pd.to_numeric(col, errors="coerce").to_numpy(dtype=float)


#: what makes a value a fault: the numeric columns must be finite, these also above zero
_FAULTS = {"not a finite number": lambda x: ~np.isfinite(x), "must be > 0": lambda x: ~(x > 0)}


def _first_bad(df: pd.DataFrame, columns: Iterable[str],
               bad: Callable[[np.ndarray], np.ndarray]) -> Iterator[tuple[int, str, object]]:
    for c in columns:
        idx = np.flatnonzero(bad(_values(df, c)))
        if idx.size:
            v = df[c].iloc[idx[0]]
            yield int(idx[0]), c, v.item() if isinstance(v, np.generic) else v


def check_finite(df: pd.DataFrame, columns: Iterable[str], source: str,
                 rows: np.ndarray | None = None) -> None:
    """Every value a finite number; else name the first bad row (the file's, given
    ``rows``: see :func:`row_number`) and column."""
    for i, c, v in _first_bad(df, columns, _FAULTS["not a finite number"]):
        raise ValueFault(f"{_where(source, row_number(rows, i), c)}: value {v!r} is not a "
                         f"finite number{_not_a_number_hint(c, v)}")


#: a clock time or a date and time (``07:05:13.120``, ``2026-12-24T07:05:13Z``)
_TIME_STAMP = re.compile(r"^\s*(\d{4}-\d{2}-\d{2}[T ])?\d{1,2}:\d{2}(:\d{2}([.,]\d+)?)?")


def _not_a_number_hint(column: str, value: object) -> str:
    """What a text value that is not a number looks like, with the fix ("" for none); a
    missing friction, what needs it on every row."""
    if column == "mu" and isinstance(value, float) and math.isnan(value):
        return ("; evaluating needs the friction on every row (rfe train reads a row "
                "without mu as an unlabelled row, rfe estimate and rfe fusion-fit as a row "
                "they estimate and filter but do not score)")
    if not isinstance(value, str):
        return ""
    if DECIMAL_COMMA.match(value):
        return ("; it has a decimal comma, which a comma-separated file cannot hold: write the "
                "numbers with a point, or separate the fields with ';' (read with decimal "
                "commas)")
    if column == "t" and _TIME_STAMP.match(value):
        return ("; it is a time stamp without its date: write t as a number of seconds "
                "(e.g. since the log's start), of ms or us with --time-unit, or as dates and "
                "times (ISO 8601: 2026-05-01T12:00:00.010)")
    return ""


def check_positive(df: pd.DataFrame, columns: Iterable[str], source: str,
                   rows: np.ndarray | None = None) -> None:
    """Every value > 0 (normal loads); else name the first bad row and column."""
    for i, c, v in _first_bad(df, columns, _FAULTS["must be > 0"]):
        raise ValueFault(f"{_where(source, row_number(rows, i), c)}: value {v!r} must be > 0")


def _gap_bad(df: pd.DataFrame, column: str) -> dict[str, np.ndarray]:
    """Per fault, the rows of ``column`` (a column with gaps) whose value is there and bad:
    inf or a text that is not a number, or not above zero; a missing value is none."""
    x = _values(df, column)
    there = df[column].notna().to_numpy()
    return {"not a finite number": there & ~np.isfinite(x),
            "must be > 0": np.isfinite(x) & ~(x > 0)}


def check_gaps(df: pd.DataFrame, column: str, source: str,
               rows: np.ndarray | None = None) -> None:
    """A column with gaps (a log's reference ``mu``, missing where nothing measured it):
    every value there a finite number above zero; else name the first bad row."""
    for fault, bad in _gap_bad(df, column).items():
        if (idx := np.flatnonzero(bad)).size:
            v = df[column].iloc[idx[0]]
            v = v.item() if isinstance(v, np.generic) else v
            what = "is not a finite number" if fault.startswith("not") else fault
            raise ValueFault(f"{_where(source, row_number(rows, int(idx[0])), column)}: value "
                             f"{v!r} {what}{_not_a_number_hint(column, v)}; a missing value is "
                             "a row without one (an empty field or NaN)")


def gap_faults(df: pd.DataFrame, column: str) -> dict[str, np.ndarray]:
    """:func:`row_faults`' faults of a column with gaps (:func:`check_gaps`)."""
    bad = _gap_bad(df, column)
    out = {f"{column} not a finite number": bad["not a finite number"],
           f"{column} <= 0": bad["must be > 0"]}
    return {k: v for k, v in out.items() if v.any()}


def row_faults(df: pd.DataFrame, finite: Iterable[str], positive: Iterable[str],
               ) -> dict[str, np.ndarray]:
    """Per fault (``"Fx not a finite number"``, ``"Fz <= 0"``), the rows that have it: what
    :func:`check_finite` and :func:`check_positive` refuse, row by row. A value that is not
    a finite number counts under that fault only."""
    out: dict[str, np.ndarray] = {}
    for c in finite:
        out[f"{c} not a finite number"] = _FAULTS["not a finite number"](_values(df, c))
    for c in positive:
        x = _values(df, c)
        out[f"{c} <= 0"] = np.isfinite(x) & _FAULTS["must be > 0"](x)
    return {k: v for k, v in out.items() if v.any()}


def unnamed_faults(df: pd.DataFrame, named: Iterable[str]) -> dict[str, np.ndarray]:
    """Per column of ``named`` that ``df`` has (the columns that name a filtered sequence:
    ``run_id``, ``wheel``), the rows without a value (``"wheel missing"``): no sequence is
    theirs, so no filter can answer them."""
    out = {f"{c} missing": df[c].isna().to_numpy() for c in named if c in df.columns}
    return {k: v for k, v in out.items() if v.any()}


def check_named(df: pd.DataFrame, named: Sequence[str], source: str,
                rows: np.ndarray | None = None) -> None:
    """Every row has a value in each column of ``named`` that ``df`` has (the fusion's
    sequence keys); else name the first row without one (the file's, given ``rows``) and
    the fixes."""
    for fault, bad in unnamed_faults(df, named).items():
        c = fault.removesuffix(" missing")
        fuse = "vehicle" if c == "wheel" else "none"
        raise ValueFault(f"{_where(source, row_number(rows, int(np.flatnonzero(bad)[0])), c)}"
                         f": no value; the filter runs per "
                         f"{' and '.join(k for k in named if k in df.columns)}, so each row "
                         f"needs one: fill it in, or fuse without it (fuse='{fuse}'; CLI: "
                         f"--fuse {fuse})")


def slip_stiffness(slip: np.ndarray, force: np.ndarray, fz: np.ndarray,
                   ) -> tuple[float, float, int] | None:
    """Least-squares slope of F/Fz on slip through the origin over the data's own linear
    region (the rows with the smallest nonzero |slip|, :data:`LINEAR_QUANTILE` of them):
    (slope, standard error, rows), or None when there are too few rows to tell."""
    a = np.abs(slip)
    nz = a > 0
    if nz.sum() < 200:
        return None
    lin = nz & (a <= np.quantile(a[nz], LINEAR_QUANTILE))
    x, y = slip[lin], force[lin] / fz[lin]
    sxx = float(np.dot(x, x))
    if sxx == 0:
        return None
    slope = float(np.dot(x, y)) / sxx
    resid = y - slope * x
    se = float(np.sqrt(np.dot(resid, resid) / max(len(x) - 1, 1) / sxx))
    return abs(slope), se, int(lin.sum())


def check_units(df: pd.DataFrame, source: str, rows: np.ndarray | None = None) -> None:
    """Unit mistakes that thresholds miss, found with the physics: loads in kN, friction
    outside (0, 2], and slips whose slope of force over load (the tire's normalized slip
    stiffness, measured in the data's own linear region) is far too small for fractions and
    radians, as it is for percent and degrees. Each refusal names the evidence and the fix.
    """
    fz = df["Fz"].to_numpy() if "Fz" in df.columns else None
    if fz is not None:
        med = float(np.median(fz))
        if med < FZ_MIN_MEDIAN_N:
            raise DataError(f"{source}, column 'Fz': median load {med:.4g} N is far below a "
                            "tire's (kilonewtons); the column looks like kN: multiply it by "
                            "1000 (or map the right column with --columns Fz=NAME)")
    if "mu" in df.columns:
        mu = df["mu"].to_numpy()
        # a missing reference (a log to estimate, validate_table(mu_gaps=True)) is no unit
        bad = np.flatnonzero(~np.isnan(mu) & ~((mu > MU_RANGE[0]) & (mu <= MU_RANGE[1])))
        if bad.size:
            raise DataError(f"{_where(source, row_number(rows, int(bad[0])), 'mu')}: friction "
                            f"{mu[bad[0]]:g} "
                            f"is outside ({MU_RANGE[0]:g}, {MU_RANGE[1]:g}]; mu is the road's "
                            "friction coefficient (dry asphalt about 1), not a percentage")
    fixes = {"kappa": ("Fx", "slip ratio", "percent", "divide it by 100"),
             "alpha": ("Fy", "slip angle", "degrees",
                       "load with alpha_unit='deg' (CLI: --alpha-unit deg)")}
    for slip, (force, name, unit, fix) in fixes.items():
        if not {slip, force, "Fz"} <= set(df.columns):
            continue
        est = slip_stiffness(df[slip].to_numpy(), df[force].to_numpy(), fz)
        if est is None:
            continue
        slope, se, n = est
        if slope + 4 * se < STIFFNESS_MIN[slip]:
            stiffness = (f"the tire's normalized {name} stiffness in the data's linear region "
                         f"is {slope:.3g} +- {se:.2g} ({force}/(Fz*{slip}) over {n} rows), "
                         "far below a tire's (about 10-30)")
            share = force_share(df[force].to_numpy(), fz)
            if share is not None and share < FORCE_SHARE_KN:
                # a slip in percent or degrees leaves its force its size; a force in kN
                # beside a load in N shrinks its force-over-load a thousandfold
                raise DataError(
                    f"{source}, column {force!r}: {stiffness}, and {force} reaches only "
                    f"{share:.2g} of the load (99th percentile of |{force}|/Fz; a tire's "
                    "0.1-1 whenever it brakes or turns): the column looks like kN beside a "
                    "load in N: multiply it by 1000 (or map the right column with --columns)")
            raise DataError(f"{source}, column {slip!r}: {stiffness}; the column looks like "
                            f"{unit}: {fix}")


def force_share(force: np.ndarray, fz: np.ndarray) -> float | None:
    """The 99th percentile of |force| / Fz over the rows with a force (a logger's zeros
    before its sensors start say nothing), or None with fewer than 200 of them."""
    ratio = np.abs(force) / fz
    ratio = ratio[ratio > 0]
    return float(np.quantile(ratio, 0.99)) if ratio.size >= 200 else None


#: the largest median step of a sequence's time column ``t``, in seconds, taken as a log's
#: own: force logs run at 50 Hz-2 kHz, so a step of 1-20 is milliseconds and one of
#: 500-20,000 microseconds; at 2 Hz the fusion's default hazard (0.625 change points a
#: second) forgets 92 % in a block of eight samples anyway
TIME_STEP_MAX = 0.5
#: the positive steps a sequence needs before its median step is judged
TIME_STEPS_MIN = 10


def check_time_order(t: np.ndarray, source: str, earlier: float | None = None) -> None:
    """Refuse a sequence's ``t`` that goes back in time (``earlier``: the sequence's last
    ``t`` before these, from an earlier chunk). Where it goes back at few places (at most one
    in 100 steps), the log likely holds runs one after another, each from its own t = 0,
    which the filter would fuse as one road: the refusal says to tell them apart by a
    ``run_id`` (sorting them by t would interleave them)."""
    t = np.asarray(t, dtype=np.float64)
    if earlier is not None and len(t):
        t = np.r_[earlier, t]
    steps = np.diff(t)
    back = np.flatnonzero(steps < 0)
    if not back.size:
        return
    before, after = t[back[0]], t[back[0] + 1]
    runs = back.size <= max(1, steps.size // 100)
    raise DataError(f"{source} go back in time (column 't') at {back.size:,} place(s), first "
                    f"from {before:g} to {after:g}; "
                    + ("a log of runs one after another, each from its own start, needs a "
                       "run_id column that tells them apart (the filter runs per run_id and "
                       "wheel); otherwise " if runs else "")
                    + "sort the log by t within each sequence before fusing, or pass --fuse "
                    "none")


def source_diffs(t: np.ndarray, sources: np.ndarray | None = None) -> np.ndarray:
    """A sequence's steps between consecutive samples (``t`` in time order), each source's
    own where ``sources`` gives one per row (integer codes: the wheels one filter takes)."""
    t = np.asarray(t, dtype=np.float64)
    if sources is None:
        return np.diff(t)
    order = np.argsort(sources, kind="stable")  # stable: each source's rows stay in order
    return np.diff(t[order])[sources[order][1:] == sources[order][:-1]]


def check_time_repeats(t: np.ndarray, source: str, sources: np.ndarray | None = None,
                       values: np.ndarray | None = None) -> None:
    """Refuse a sequence most of whose samples share their instant with the one before
    (per source, ``sources`` as for :func:`source_diffs`), once it shows
    :data:`TIME_STEPS_MIN` such repeats: a clock coarser than the samples (whole seconds; a
    large ``t`` stored as float32, at 1.7e9 s a step of 128 s) or several wheels in a log
    without its wheel column. The filter takes a repeated instant's samples without a
    process step between them and the next instant's step as the sequence's, so each
    stretch fuses as one instant (measured: the demo's run over its test maneuvers with
    ``t`` as float32 epoch seconds fused to MAE 0.095 and 90 % coverage 73.1 %, against 0.062
    and 97.5 %, with no other sign; with ``t`` in whole seconds over a log of more than 10 s
    the step check said to pass ``--time-unit ms``). A few repeated rows pass. ``values``:
    a row of numbers per sample (its likelihood terms) by which a sample written twice, the
    same instant and every value as the row before, is told from a coarse clock and named
    as what it is."""
    steps = source_diffs(t, sources)
    repeats = int(np.count_nonzero(steps == 0))
    if repeats < TIME_STEPS_MIN or 2 * repeats <= steps.size:
        return
    if values is not None and len(t) > 1:
        again = (np.diff(t) == 0) & np.all(values[1:] == values[:-1], axis=1)
        if 2 * int(again.sum()) >= repeats:
            raise DataError(f"{source}: {int(again.sum()):,} of its {len(t):,} rows repeat the "
                            "row before exactly (its time and every value): the log holds "
                            "samples twice (a logger that wrote its buffer twice?), which the "
                            "fusion would count twice; drop the repeats (pandas: "
                            "df.drop_duplicates()) or pass --fuse none")
    raise DataError(f"{source}, column 't': {repeats:,} of its {steps.size:,} steps between "
                    "samples are 0: t is coarser than the samples (whole seconds, or large "
                    "values stored as float32) or the sequence holds several wheels; the "
                    "fusion needs each sample's own time: give t at the sample rate in "
                    "float64 seconds, name the wheel column (--columns wheel=NAME) or fuse "
                    "the wheels as one (--fuse vehicle), or pass --fuse none")


def check_time_step(t: np.ndarray, source: str) -> None:
    """Refuse a sequence's ``t`` (seconds, in time order) whose median step between samples
    exceeds :data:`TIME_STEP_MAX`: a log in milliseconds or microseconds, which the fusion
    over time would read as samples seconds or hours apart, every one a change point (its
    fused posterior no narrower than one sample's), with no other sign. Silent with fewer
    than :data:`TIME_STEPS_MIN` steps; gaps (dropouts) do not move the median."""
    steps = np.diff(np.asarray(t, dtype=np.float64))
    steps = steps[steps > 0]
    if steps.size < TIME_STEPS_MIN:
        return
    step = float(np.median(steps))
    if step <= TIME_STEP_MAX:
        return
    unit, name, scale = ("ms", "milliseconds", 1e-3) if step <= 100 else \
        ("us", "microseconds", 1e-6)
    raise DataError(f"{source}, column 't': the median step between samples is {step:g}, a "
                    f"sample every {step:g} s if t is in seconds; it looks like {name} "
                    f"({1 / (step * scale):.3g} Hz): pass --time-unit {unit} (or convert t to "
                    "seconds); the fusion over time needs t in seconds, and without fusion "
                    "(--fuse none) t is not used")


def _plain(value: object) -> object:
    """A NumPy scalar as Python's own (its repr then reads as the log's value)."""
    return value.item() if isinstance(value, np.generic) else value


def sign_agreement(slip: np.ndarray, force: np.ndarray, sign: float,
                   ) -> tuple[float, int] | None:
    """(the share of the rows with |slip| > :data:`SIGN_SLIP_MIN` whose force has ``sign``
    times the slip's sign, those rows), or None with fewer than :data:`SIGN_ROWS_MIN`."""
    big = np.abs(slip) > SIGN_SLIP_MIN
    n = int(big.sum())
    if n < SIGN_ROWS_MIN:
        return None
    return float(np.mean(np.sign(force[big]) == sign * np.sign(slip[big]))), n


def check_signs(df: pd.DataFrame, source: str) -> None:
    """Axes of another sign, which units and ranges cannot tell: a log whose slip angle or
    slip ratio is defined the other way round (SAE's angle, a braking-positive ratio, one
    side of the car mirrored) passes every other check and gives friction of nonsense (the
    model explains the forces with friction below zero). Judged per wheel (the ``wheel``
    column, when there is one) on the rows whose |slip| exceeds :data:`SIGN_SLIP_MIN`; silent
    with fewer than :data:`SIGN_ROWS_MIN` of them. The refusal names the fix."""
    if len(df) < SIGN_ROWS_MIN:  # no wheel can have enough rows (a few rows of a stream)
        return
    groups = ([(_plain(w), g) for w, g in df.groupby("wheel", sort=False)]
              if "wheel" in df.columns else [(None, df)])
    for slip, (force, sign) in FORCE_SIGNS.items():
        if not {slip, force} <= set(df.columns):
            continue
        judged, flipped = [], []
        for wheel, g in groups:
            got = sign_agreement(g[slip].to_numpy(np.float64), g[force].to_numpy(np.float64),
                                 sign)
            if got is None:
                continue
            judged.append(wheel)
            if got[0] < SIGN_AGREE_MIN:
                flipped.append((wheel, *got))
        if not flipped:
            continue
        wheel, agree, n = flipped[0]
        rel = "the sign of" if sign > 0 else "the sign opposite to"
        where = "" if wheel is None else f", wheel {wheel!r}"
        said = (f"{source}{where}: {force!r} has {rel} {slip!r} in {agree:.0%} of the {n:,} "
                f"rows with |{slip}| > {SIGN_SLIP_MIN:g}, where rfe_pyro's axes (ISO-W, as "
                "MFeval's and a .tir file's) give it that sign at every friction")
        if len(flipped) < len(judged):
            names = ", ".join(repr(w) for w, _, _ in flipped)
            raise DataError(f"{said}, as the log's other wheels do: the log mirrors wheel(s) "
                            f"{names}; negate their {slip} (or {force}) in the log")
        raise DataError(f"{said}: the log's {slip} is defined the other way round; negate it "
                        f"(or {force}) with a minus sign in --columns, e.g. --columns "
                        f"{slip}=-{slip} ({slip}=-NAME for the log's own NAME)")


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename onto it only if the block succeeds.

    A failure leaves no partial output behind: neither the file nor the folders made for it
    (missing parents are made, and removed again when the block fails and they are empty).
    """
    path = Path(path)
    made = [p for p in reversed(path.absolute().parents) if not p.exists()]
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    done = False
    try:
        yield tmp_path
        ordinary_mode(tmp_path)
        os.replace(tmp_path, path)
        done = True
    finally:
        if tmp_path.exists():
            tmp_path.unlink()
        for folder in () if done else reversed(made):
            try:
                folder.rmdir()  # only where empty: another writer's files stay
            except OSError:
                break


def _section_markers(name: str) -> tuple[str, str]:
    return (f"<!-- rfe section {name}: written by a command, do not edit -->",
            f"<!-- rfe end {name} -->")


def has_section(path: str | Path, name: str) -> bool:
    """Whether the page at ``path`` holds the section ``name`` (see :func:`write_section`)."""
    path = Path(path)
    return path.is_file() and _section_markers(name)[0] in path.read_text()


def write_section(path: str | Path, name: str, body: str, title: str = "# Results") -> None:
    """Put ``body`` into section ``name`` of the Markdown page at ``path``, atomically.

    A page such as docs/results.md is shared by several commands; each owns the part between
    its markers and replaces only that, so one command never overwrites what another wrote
    (text outside every section stays as it is). A missing section is appended; a missing
    page starts with ``title``. Every write also rebuilds the page's table of contents
    (:func:`with_contents`), since many sections share a heading. Callers decide whether
    replacing their earlier section needs ``--force`` (:func:`has_section`)."""
    path = Path(path)
    begin, end = _section_markers(name)
    block = f"{begin}\n{body.strip()}\n{end}"
    with _page_lock(path):
        _replace_section(path, name, block, title)


@contextmanager
def _page_lock(path: Path) -> Iterator[None]:
    """Serialize the read-modify-write of a page between processes (two benchmarks that end
    together would otherwise each write the page they read, and one section would be lost):
    an exclusive lock on the page's folder, so no lock file is left beside it."""
    import fcntl

    fd = os.open(path.parent if str(path.parent) else ".", os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def _replace_section(path: Path, name: str, block: str, title: str) -> None:
    old = path.read_text() if path.is_file() else f"{title}\n"
    new = _swap_block(old, _section_markers(name), block,
                      f"{path}: section {name!r}; repair or remove the section by hand")
    if new is None:
        new = old.rstrip("\n") + "\n\n" + block + "\n"
    with atomic_path(path) as tmp:
        tmp.write_text(with_contents(new))


def _swap_block(page: str, markers: tuple[str, str], block: str, what: str) -> str | None:
    """``page`` with the text from ``markers``' begin to its end replaced by ``block``, or
    None where the begin marker is absent; a begin without its end is refused (``what``
    names the block and the fix)."""
    begin, end = markers
    i = page.find(begin)
    if i < 0:
        return None
    j = page.find(end, i)
    if j < 0:
        raise ValueError(f"{what}: no end marker {end!r}")
    return page[:i] + block + page[j + len(end):]


#: the markers of a page's table of contents, which every section write rebuilds
CONTENTS_MARKERS = ("<!-- rfe contents: written by a command, do not edit -->",
                    "<!-- rfe end contents -->")
# any section's begin marker, from the one place that spells it
_SECTION_BEGIN = re.compile("(.+?)".join(map(re.escape, _section_markers("\0")[0].split("\0"))))


def with_contents(page: str) -> str:
    """``page`` with its table of contents (one row per section, in page order: its name,
    which tells apart sections of the same heading, and its first ``## `` heading) rebuilt
    after the page's title line, or put there if the page has none yet."""
    rows = []
    for k, m in enumerate(_SECTION_BEGIN.finditer(page), 1):
        name = m.group(1)
        stop = page.find(_section_markers(name)[1], m.end())
        body = page[m.end(): stop if stop >= 0 else len(page)]
        head = next((ln[3:].strip() for ln in body.splitlines() if ln.startswith("## ")), "")
        rows.append(f"| {k} | {_cell(name)} | {_cell(head)} |")
    begin, end = CONTENTS_MARKERS
    block = "\n".join([begin, "## Contents", "",
                       "Every section below, in page order, by the name its command gives it.",
                       "", "| # | section | heading |", "|---|---|---|", *rows, end])
    new = _swap_block(page, CONTENTS_MARKERS, block,
                      "the page's contents; remove the contents block by hand")
    if new is not None:
        return new
    first, _, rest = page.partition("\n")
    if first.startswith("# "):
        return f"{first}\n\n{block}\n\n{rest.lstrip(chr(10))}"
    return f"{block}\n\n{page}"


def _cell(text: str) -> str:
    return text.replace("|", "\\|")
