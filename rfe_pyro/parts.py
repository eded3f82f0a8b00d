"""Registries of named parts: what a spec names, a saved run records and a reload rebuilds.

A :class:`Registry` maps a name to a factory (a class or function). Its keyword arguments
split in two: *context* the builder supplies (the normalizer, the tire, the model's prior,
...; a factory takes those it declares) and *arguments* the user chooses, which a spec
stores as JSON (``prior_args={"high": 1.2}``). A user registers a part of their own with the
decorator (``@register_decoder("mine")``); its ``module:qualname`` is recorded in the run, so
a reload imports that module first and rebuilds it.
"""

from __future__ import annotations

import importlib
import inspect
import json
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from rfe_pyro.fields import fits, say

__all__ = ["Registry", "PartEntry", "parse_part", "format_part"]


@dataclass(frozen=True)
class PartEntry:
    name: str
    factory: Callable[..., Any]
    builtin: bool

    @property
    def import_path(self) -> str:
        return f"{self.factory.__module__}:{self.factory.__qualname__}"

    def parameters(self) -> dict[str, inspect.Parameter]:
        return dict(inspect.signature(self.factory).parameters)


class Registry:
    """Named factories of one kind of part (``kind``: prior, likelihood, decoder, guide);
    ``context`` names the keyword arguments the builder supplies."""

    def __init__(self, kind: str, context: Iterable[str] = ()) -> None:
        self.kind = kind
        self.context = frozenset(context)
        self._entries: dict[str, PartEntry] = {}

    def __contains__(self, name: object) -> bool:
        return name in self._entries

    def __iter__(self):
        return iter(sorted(self._entries))

    def names(self) -> list[str]:
        return sorted(self._entries)

    def register(self, name: str, factory: Callable | None = None, *, replace: bool = False,
                 builtin: bool = False):
        """Register ``factory`` under ``name``; without ``factory``, a decorator."""
        def add(f: Callable) -> Callable:
            old = self._entries.get(name)
            if old is not None and not replace and old.factory is not f and (
                    old.import_path != PartEntry(name, f, builtin).import_path):
                raise ValueError(f"a {self.kind} named {name!r} is registered already "
                                 f"({old.import_path}); pass replace=True or pick a new name")
            self._entries[name] = PartEntry(name, f, builtin)
            return f
        return add if factory is None else add(factory)

    def entry(self, name: str, import_path: str | None = None) -> PartEntry:
        """The entry for ``name``, importing ``import_path``'s module first if needed."""
        if name not in self._entries and import_path:
            module = import_path.split(":", 1)[0]
            try:
                importlib.import_module(module)
            except ImportError as exc:
                raise ValueError(f"{self.kind} {name!r} is defined in {module}, which cannot "
                                 f"be imported ({exc}); make it importable (or import it) "
                                 "first") from None
        if name not in self._entries:
            raise ValueError(f"unknown {self.kind} {name!r}; registered: "
                             f"{', '.join(self.names())}"
                             + ("" if import_path else "; a user part must be registered "
                                "(imported) before use"))
        return self._entries[name]

    def user_args(self, name: str) -> dict[str, Any]:
        """The user-settable arguments of ``name`` with their defaults."""
        return {k: (None if p.default is inspect.Parameter.empty else p.default)
                for k, p in self.entry(name).parameters().items()
                if k not in self.context and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}

    def validate(self, name: str, args: Mapping[str, Any], import_path: str | None = None,
                 ) -> None:
        """Refuse an unknown name or argument, naming what exists."""
        self.entry(name, import_path)
        known = self.user_args(name)
        bad = [k for k in args if k not in known]
        if bad:
            raise ValueError(f"{self.kind} {name!r} has no argument(s) {', '.join(bad)}; "
                             f"it takes {', '.join(known) or 'none'}")
        for k, v in args.items():  # the kind of value its default says (parse_part gives
            kinds = _default_kinds(known[k])  # text it cannot read)
            if kinds and not fits(v, kinds):
                raise ValueError(f"{self.kind} {name!r}: {k} must be {say(kinds)} (its default "
                                 f"is {json.dumps(known[k])}), got {_shown(v)}")
        try:
            json.dumps(dict(args))
        except TypeError as exc:
            raise ValueError(f"{self.kind} {name!r} arguments must be JSON values so a run "
                             f"can record them: {exc}") from None

    def build(self, name: str, args: Mapping[str, Any] | None = None,
              import_path: str | None = None, **context: Any) -> Any:
        """Call the factory with the user ``args`` and the context keys it declares."""
        entry = self.entry(name, import_path)
        args = dict(args or {})
        self.validate(name, args)
        params = entry.parameters()
        takes_all = any(p.kind is p.VAR_KEYWORD for p in params.values())
        given = {k: v for k, v in context.items() if takes_all or k in params}
        try:
            return entry.factory(**given, **args)
        except TypeError as exc:
            raise ValueError(f"cannot build {self.kind} {name!r} with {args}: {exc}") from None

    def describe(self) -> str:
        """One line per part: ``name(arg=default, ...)``, for ``--help``."""
        return "; ".join(
            f"{n}({', '.join(f'{k}={v!r}' for k, v in self.user_args(n).items())})"
            for n in self.names())

    def import_path(self, name: str) -> str | None:
        """The module:qualname of a user part (None for a built-in)."""
        e = self.entry(name)
        return None if e.builtin else e.import_path


def _default_kinds(default: Any) -> frozenset[type] | None:
    """The kind of value an argument with this default takes (a count's default is a whole
    number, a scale's a number, a switch's true or false), or None where the default does
    not say (None, text, lists)."""
    return frozenset({type(default)}) if type(default) in (bool, int, float) else None


def _shown(value: Any) -> str:
    """A value as it is written in a part's text (JSON where it is JSON)."""
    try:
        return json.dumps(value)
    except TypeError:
        return repr(value)


def _value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def parse_part(text: str) -> tuple[str, dict[str, Any]]:
    """``"truncnormal:low=0,high=1.2"`` -> ("truncnormal", {"low": 0, "high": 1.2});
    values are JSON (numbers, true/false, null, "strings") or else plain strings."""
    name, _, rest = text.partition(":")
    args: dict[str, Any] = {}
    for item in filter(None, (s.strip() for s in rest.split(","))):
        k, eq, v = item.partition("=")
        if not eq or not k.strip():
            raise ValueError(f"part argument {item!r} in {text!r} must look like name=value")
        args[k.strip()] = _value(v.strip())
    if not name.strip():
        raise ValueError(f"part {text!r} needs a name before the ':'")
    return name.strip(), args


def format_part(name: str, args: Mapping[str, Any]) -> str:
    """Inverse of :func:`parse_part`."""
    if not args:
        return name
    return name + ":" + ",".join(f"{k}={json.dumps(v)}" for k, v in args.items())
