"""Logs with a column per wheel, as a vehicle's logger writes them: one row per instant, each
wheel's channels in columns of their own (``Fz_FL``, ``Fz_FR``, ... ``SR_RR``), read as the
schema's rows, one per tire and instant.

:class:`WheelColumns` names the layout: a ``pattern`` that makes a wheel's column from a
quantity's name (``"{name}_{wheel}"``) and the ``wheels``. A column the pattern makes for a
wheel is that wheel's; every other column (the time, a run id, a road friction measured once
for the car) is every wheel's. :func:`wheel_plan` splits a file's columns so and refuses, in
one line, what no reading makes safe: a quantity logged for some wheels only, a quantity
logged both per wheel and once, a ``wheel`` column beside per-wheel ones, a pattern that
matches nothing. :func:`melt_wheels` turns the rows: file row i, wheel j becomes row
``i * len(wheels) + j``, with a ``wheel`` column (so each wheel is one sequence for the
filter, and the output stays in the log's time order). :func:`guess_wheel_columns` names
the layout of a file that lacks the schema's columns but has them per wheel, for the fix in
the error that refuses it.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from rfe_pyro.data.schema import WHEELS
from rfe_pyro.data.validation import DataError

__all__ = ["WheelColumns", "WheelPlan", "wheel_plan", "melt_wheels",
           "guess_wheel_columns", "check_not_wide", "WheelRows"]

#: the layouts :func:`guess_wheel_columns` tries, common in loggers' exports
_GUESSES = ("{name}_{wheel}", "{name}{wheel}", "{wheel}_{name}", "{name}.{wheel}",
            "{name}[{wheel}]", "{name} {wheel}", "{name}-{wheel}")


@dataclass(frozen=True)
class WheelColumns:
    """A log with a column per wheel: ``pattern`` makes a wheel's column name from a
    quantity's (``{name}``, the log's own name, as ``--columns`` maps it) and the wheel's
    (``{wheel}``, one of ``wheels``)."""

    pattern: str = "{name}_{wheel}"
    wheels: tuple[str, ...] = WHEELS

    def __post_init__(self) -> None:
        fields = re.findall(r"\{([^{}]*)\}", self.pattern)
        if sorted(fields) != ["name", "wheel"]:
            raise ValueError(f"the wheel-column pattern must hold {{name}} and {{wheel}} once "
                             f"each (e.g. '{{name}}_{{wheel}}'), got {self.pattern!r}")
        if not self.wheels or len(set(self.wheels)) != len(self.wheels) or not all(
                isinstance(w, str) and w and "," not in w for w in self.wheels):
            raise ValueError(f"wheels must be distinct non-empty names, got {self.wheels!r}")

    def regex(self) -> re.Pattern:
        """The pattern as a regular expression with the groups ``name`` and ``wheel``."""
        wheels = "|".join(re.escape(w) for w in sorted(self.wheels, key=len, reverse=True))
        parts = re.split(r"(\{name\}|\{wheel\})", self.pattern)
        return re.compile("".join(
            "(?P<name>.+?)" if p == "{name}" else f"(?P<wheel>{wheels})" if p == "{wheel}"
            else re.escape(p) for p in parts if p))

    def column(self, name: str, wheel: str) -> str:
        return self.pattern.replace("{name}", name).replace("{wheel}", wheel)

    def describe(self) -> str:
        return f"a column per wheel ('{self.pattern}', wheels {', '.join(self.wheels)})"

    def to_dict(self) -> dict:
        """As a run's config records it (``data.wheel_columns``)."""
        return {"pattern": self.pattern, "wheels": list(self.wheels)}

    @classmethod
    def from_dict(cls, d: Mapping) -> WheelColumns:
        return cls(d["pattern"], tuple(d["wheels"]))


@dataclass(frozen=True)
class WheelPlan:
    """How a file's columns are read: ``names``, the quantities logged per wheel (the log's
    own names), and ``shared``, the columns every wheel's rows get."""

    layout: WheelColumns
    names: tuple[str, ...]
    shared: tuple[str, ...]


def wheel_plan(columns: list[str], layout: WheelColumns, source: str) -> WheelPlan:
    """Split ``columns`` into per-wheel quantities and shared columns, or refuse."""
    rx = layout.regex()
    found: dict[str, set[str]] = {}
    shared = []
    for col in columns:
        m = rx.fullmatch(str(col))
        if m is None:
            shared.append(str(col))
        else:
            found.setdefault(m["name"], set()).add(m["wheel"])
    if not found:
        if "wheel" in shared:
            raise DataError(f"{source}: has a 'wheel' column, a row per tire already, and no "
                            f"column named as {layout.describe()}; read it without "
                            "--wheel-columns")
        guess = guess_wheel_columns(columns, ("Fz",))
        hint = ("" if guess is None else f" (its columns look like '{guess.pattern}', e.g. "
                f"{guess.column('Fz', guess.wheels[0])!r})")
        raise DataError(f"{source}: no column is named as {layout.describe()}{hint}; give "
                        "the pattern its columns follow (--wheel-columns) and its wheels "
                        f"(--wheels); the file has {', '.join(map(repr, columns[:12]))}"
                        + (", ..." if len(columns) > 12 else ""))
    for name, wheels in found.items():
        if len(wheels) < len(layout.wheels):
            lacks = [layout.column(name, w) for w in layout.wheels if w not in wheels]
            raise DataError(f"{source}: {name!r} is logged for wheels "
                            f"{', '.join(w for w in layout.wheels if w in wheels)} only (no "
                            f"{', '.join(map(repr, lacks))}); name the wheels the log has "
                            "with --wheels")
    both = [n for n in found if n in shared]
    if both:
        raise DataError(f"{source}: {both[0]!r} is logged both per wheel "
                        f"({layout.column(both[0], layout.wheels[0])!r}, ...) and once; "
                        "drop or rename one")
    if "wheel" in shared:
        raise DataError(f"{source}: has a 'wheel' column and columns per wheel; a log is one "
                        "or the other (without --wheel-columns it is read a row per tire)")
    return WheelPlan(layout, tuple(found), tuple(shared))


def melt_wheels(df: pd.DataFrame, plan: WheelPlan) -> pd.DataFrame:
    """The rows of ``df`` (a file's rows, as read) a row per wheel: file row i, wheel j at
    ``i * len(wheels) + j``, the shared columns repeated, the per-wheel ones by their
    quantity's name, and ``wheel``."""
    wheels = plan.layout.wheels
    k = len(wheels)
    out = {c: np.repeat(df[c].to_numpy(), k) for c in plan.shared}
    out["wheel"] = np.tile(np.asarray(wheels, dtype=object), len(df))
    for name in plan.names:
        cols = [df[plan.layout.column(name, w)].to_numpy() for w in wheels]
        out[name] = np.stack(cols, axis=1).reshape(-1)
    return pd.DataFrame(out)


class WheelRows:
    """The file rows of :func:`melt_wheels`' rows as errors name them (``"12, wheel FL"``),
    made only when asked: ``rows[i]`` is row i's label; ``rows[mask]`` the rows kept."""

    def __init__(self, numbers: np.ndarray, wheels: Sequence[str],
                 pos: np.ndarray | None = None) -> None:
        self.numbers, self.wheels = numbers, tuple(wheels)
        self.pos = np.arange(len(numbers) * len(wheels)) if pos is None else pos

    def __getitem__(self, key):
        if isinstance(key, (int, np.integer)):
            p, k = int(self.pos[key]), len(self.wheels)
            return f"{int(self.numbers[p // k])}, wheel {self.wheels[p % k]}"
        return WheelRows(self.numbers, self.wheels, self.pos[key])


def guess_wheel_columns(columns: Sequence[str], require: Sequence[str]) -> WheelColumns | None:
    """The layout of :data:`_GUESSES` with the default wheels under which ``columns`` hold
    every name of ``require`` for every wheel, or None."""
    have = set(map(str, columns))
    for pattern in _GUESSES:
        layout = WheelColumns(pattern)
        if all(layout.column(n, w) in have for n in require for w in layout.wheels):
            return layout
    return None


def check_not_wide(present: Sequence[str], require: Sequence[str],
                   columns: Mapping[str, str] | None, source: str) -> None:
    """Refuse a file (its columns as read, ``present``) that lacks the schema's columns, by
    their own names (``columns``), but has them per wheel, naming its layout (the generic
    missing-column error would list every wheel's column)."""
    own = [(columns or {}).get(c, c).lstrip("-") for c in require]  # "-SA": SA negated
    missing = [c for c in own if c not in present]
    layout = guess_wheel_columns(present, missing) if missing else None
    if layout is not None:
        example = ", ".join(layout.column(missing[0], w) for w in layout.wheels)
        raise DataError(f"{source}: has a column per wheel ({example}); read it so with "
                        f"--wheel-columns '{layout.pattern}' (wheels "
                        f"{', '.join(layout.wheels)}; others with --wheels)")
