"""The units a CSV log's line of units declares (``s,-,rad,N,N,N`` under its header, as
loggers write it), checked against the units the log is read in.

The line is read past like the header's preamble (:class:`~rfe_pyro.data.csvfiles.CsvFormat`
``units``); what it says of the schema's quantities must agree with how they are read: a
time in ms with ``time_unit="ms"`` (``--time-unit ms``), a slip angle in degrees with
``alpha_unit="deg"`` (``--alpha-unit deg``), slip ratios and friction without a unit, forces
in N, an aligning moment in N·m. A column may name its unit instead (``Slip Angle [deg]``,
mapped by ``columns``), judged alike. Where it disagrees, or names a unit none of these is,
the log is refused in one line with the fix: the line is the logger's own word on its
units, so a disagreement is a misread log, never a guess to override. A field left blank
declares nothing.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence

from rfe_pyro.data.validation import DataError
from rfe_pyro.data.wide import WheelPlan

__all__ = ["UNIT_SPELLINGS", "ALWAYS_JUDGED", "schema_units", "melted_units",
           "check_declared_units"]

_NONE = {"-": "1", "1": "1", "": "1", "ratio": "1", "%": "%"}
#: the units each quantity may be declared in, by how loggers write them (matched in lower
#: case without brackets and spaces: "[ms]", "(deg)", "Ms")
UNIT_SPELLINGS: dict[str, dict[str, str]] = {
    "t": {"s": "s", "sec": "s", "second": "s", "seconds": "s", "ms": "ms", "msec": "ms",
          "us": "us", "µs": "us", "μs": "us", "usec": "us"},
    "alpha": {"rad": "rad", "radian": "rad", "radians": "rad", "deg": "deg", "°": "deg",
              "degree": "deg", "degrees": "deg"},
    "kappa": _NONE,
    "mu": _NONE,
    **{f: {"n": "N", "kn": "kN"} for f in ("Fz", "Fx", "Fy")},
    "Mz": {**dict.fromkeys(("nm", "n·m", "n*m", "n.m", "n-m"), "N·m"),
           **dict.fromkeys(("knm", "kn·m", "kn*m", "kn.m", "kn-m"), "kN·m")},
}
#: the quantities judged whether or not the model reads them: the fusion's time and the
#: reference friction that labels or scores the rows
ALWAYS_JUDGED = ("t", "mu")

#: the units each quantity is read in, as the refusal of another names them
_READ_IN = {"t": "s, ms, us", "alpha": "rad, deg", "kappa": "none: -", "mu": "none: -",
            **{f: "N" for f in ("Fz", "Fx", "Fy")}, "Mz": "N·m"}


def _spelled(unit: str) -> str:
    return "".join(unit.strip().strip("[]()").split()).lower()


#: a unit in brackets at the end of a column's name ("Slip Angle [deg]", "Fz (kN)")
_NAMED_UNIT = re.compile(r"[\[(]([^\[\]()]+)[\])]\s*$")


def schema_units(units: Mapping[str, str], columns: Mapping[str, str] | None,
                 read: Sequence[str] | None = None) -> dict[str, tuple[str, str, bool]]:
    """The declared unit of each schema quantity the log has, as ``{quantity: (file column,
    unit as written, whether the line of units gives it)}``: ``units`` the line's fields by
    their column, ``columns`` the mapping schema name -> file column (a negated ``-SA`` is
    the column ``SA``). A column the line gives no unit, or a log without the line, may name
    its unit in brackets (``--columns alpha='Slip Angle [deg]'``); text there that is no unit
    of the quantity is part of the name (``Fx (wheel 1)``), not judged. ``read``: the
    quantities the model reads (None: all), judged beside :data:`ALWAYS_JUDGED` (an
    aligning moment in kN·m matters only to a run that observes it)."""
    out = {}
    for quantity, spellings in UNIT_SPELLINGS.items():
        if read is not None and quantity not in read and quantity not in ALWAYS_JUDGED:
            continue
        column = (columns or {}).get(quantity, quantity)
        if column.startswith("-") and column not in units and column[1:] in units:
            column = column[1:]
        if units.get(column, "").strip():
            out[quantity] = (column, units[column], True)
        elif (m := _NAMED_UNIT.search(column.lstrip("-"))) and _spelled(m[1]) in spellings:
            out[quantity] = (column.lstrip("-"), m[1], False)
    return out


def melted_units(units: Mapping[str, str], plan: WheelPlan, source: str) -> dict[str, str]:
    """The units of a log with a column per wheel, by the names its rows are read under (a
    quantity's unit the same in every wheel's column, else refused)."""
    out = {c: units[c] for c in plan.shared if c in units}
    for name in plan.names:
        given = {w: units.get(plan.layout.column(name, w), "") for w in plan.layout.wheels}
        if len({_spelled(u) for u in given.values()}) > 1:
            shown = ", ".join(f"{plan.layout.column(name, w)} in {u!r}" for w, u in given.items())
            raise DataError(f"{source}: its line of units gives {name!r} in units that differ "
                            f"between the wheels ({shown}); log one unit for all wheels")
        out[name] = next(iter(given.values()))
    return out


def check_declared_units(declared: Mapping[str, tuple[str, str, bool]], source: str,
                         alpha_unit: str = "rad", time_unit: str = "s") -> None:
    """Refuse a log whose line of units (:func:`schema_units`) disagrees with the units it is
    read in, or names a unit a quantity is not read in, in one line naming the fix."""
    for quantity, (column, written, lined) in declared.items():
        said = (f"{source}: its line of units gives column {column!r} in {written!r}" if lined
                else f"{source}: its column {column!r} names its unit {written!r}")
        unit = UNIT_SPELLINGS[quantity].get(_spelled(written))
        if unit is None:
            raise DataError(f"{said}, not a unit {quantity} is read in "
                            f"({_READ_IN[quantity]}); fix that field of the line, or leave it "
                            "blank")
        if quantity == "t" and unit != time_unit:
            raise DataError(f"{said}; read it so: --time-unit {unit} (time_unit={unit!r} in "
                            "Python)")
        if quantity == "alpha" and unit != alpha_unit:
            raise DataError(f"{said}; read it so: --alpha-unit {unit} (alpha_unit={unit!r} "
                            "in Python)")
        if unit == "%":
            raise DataError(f"{said}; {quantity} is read as a fraction: divide the column by "
                            "100 (and its unit)")
        if unit in ("kN", "kN·m"):
            raise DataError(f"{said}; forces are read in N and moments in N·m: multiply the "
                            "column by 1000 (and its unit)")
