"""The kinds of value a frozen config's fields take, checked in each ``__post_init__``: a
notebook's ``TrainConfig(steps="100")`` or ``FusionConfig(grid=100.5)`` is refused by name,
not met later as a TypeError from a comparison or a fractional count."""

from __future__ import annotations

import dataclasses
import math
import numbers
import os
import types
import typing
from functools import cache

import numpy as np

__all__ = ["check_kinds", "fits", "say"]

#: the simple types whose values are checked; fields of other types (tuples, parts,
#: mappings) are left to their own checks
_SIMPLE = (bool, int, float, str, type(None))


@cache
def _field_kinds(cls: type) -> dict[str, frozenset[type]]:
    """Per field of the dataclass ``cls`` whose type is simple (or a union of simple types),
    the types it takes."""
    hints = typing.get_type_hints(cls)
    out = {}
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        args = (typing.get_args(hint) if isinstance(hint, types.UnionType)
                or typing.get_origin(hint) is typing.Union else (hint,))
        if args and all(a in _SIMPLE for a in args):
            out[f.name] = frozenset(args)
    return out


def fits(value: object, kinds: frozenset[type]) -> bool:
    """Whether ``value`` is of one of the simple types ``kinds`` (as :func:`check_kinds`
    reads them; also a part's argument against its default's type)."""
    if value is None:
        return type(None) in kinds
    if isinstance(value, bool | np.bool_):
        return bool in kinds
    if isinstance(value, numbers.Integral):
        return int in kinds or float in kinds
    if isinstance(value, numbers.Real):
        return float in kinds
    # a path where text is declared (a tire file's): what the field's users read it with
    return isinstance(value, str | os.PathLike) and str in kinds


def say(kinds: frozenset[type]) -> str:
    """The kinds in words: "a whole number", "a number", "true or false", "text", "None"."""
    words = [w for t, w in ((bool, "true or false"), (float, "a number"),
                            (str, "text"), (type(None), "None")) if t in kinds]
    if int in kinds and float not in kinds:
        words.insert(0, "a whole number")
    return " or ".join(words)


def check_kinds(config: object) -> None:
    """Refuse a field of the dataclass instance ``config`` whose value is not of its declared
    simple type (an int where a float is declared is a number; a bool is no number; numpy's
    scalars count as Python's; a path is text), or a number that is NaN or infinite (NaN
    passes every range check after, as a comparison with it is false; no setting here means
    infinity), naming the class, the field, the kind and the value."""
    for name, kinds in _field_kinds(type(config)).items():
        value = getattr(config, name)
        if not fits(value, kinds):
            raise ValueError(f"{type(config).__name__}.{name} must be {say(kinds)}, "
                             f"got {value!r}")
        if isinstance(value, numbers.Real) and not math.isfinite(value):
            raise ValueError(f"{type(config).__name__}.{name} must be a finite number, "
                             f"got {value!r}")
