"""Reader for TYDEX / MF-Tyre property files (``.tir``) into a typed parameter object.

A ``.tir`` file is an INI-like text: ``[SECTION]`` headers, ``KEY = value`` lines, ``$``
starting a comment (at line start or after a value), values that are numbers or quoted
strings, and tables: a ``{header}`` line followed by rows of numbers, as the ``[SHAPE]``
section of MF-Tyre's files holds (the contact's radial and width profile; kept in
:attr:`TireParams.tables`, read by no equation here). Only SI units are accepted; the Magic
Formula equations assume them.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path

__all__ = [
    "TireParams",
    "TirError",
    "MF61_REQUIRED",
    "read_tir",
    "parse_tir",
    "default_tire_path",
]


class TirError(ValueError):
    """A .tir file that cannot be read; the message names the file, line and key."""


# Coefficients the MF 6.1 steady-state force and aligning-moment equations read.
_SCALING = (
    "LFZO LCX LMUX LEX LKX LHX LVX LCY LMUY LEY LKY LHY LVY LTR LRES LXAL LYKA LVYKA LS LKYC LKZC"
).split()
_LONG = (
    "PCX1 PDX1 PDX2 PDX3 PEX1 PEX2 PEX3 PEX4 PKX1 PKX2 PKX3 PHX1 PHX2 PVX1 PVX2 "
    "PPX1 PPX2 PPX3 PPX4 RBX1 RBX2 RBX3 RCX1 REX1 REX2 RHX1"
).split()
_LAT = (
    "PCY1 PDY1 PDY2 PDY3 PEY1 PEY2 PEY3 PEY4 PEY5 PKY1 PKY2 PKY3 PKY4 PKY5 PKY6 PKY7 "
    "PHY1 PHY2 PVY1 PVY2 PVY3 PVY4 PPY1 PPY2 PPY3 PPY4 PPY5 RBY1 RBY2 RBY3 RBY4 RCY1 "
    "REY1 REY2 RHY1 RHY2 RVY1 RVY2 RVY3 RVY4 RVY5 RVY6"
).split()
_ALIGN = (
    "QBZ1 QBZ2 QBZ3 QBZ4 QBZ5 QBZ9 QBZ10 QCZ1 QDZ1 QDZ2 QDZ3 QDZ4 QDZ6 QDZ7 QDZ8 QDZ9 "
    "QDZ10 QDZ11 QEZ1 QEZ2 QEZ3 QEZ4 QEZ5 QHZ1 QHZ2 QHZ3 QHZ4 PPZ1 PPZ2 SSZ1 SSZ2 SSZ3 SSZ4"
).split()
_OPERATING = (
    "FNOMIN UNLOADED_RADIUS LONGVL VXLOW INFLPRES NOMPRES PRESMIN PRESMAX FZMIN FZMAX "
    "KPUMIN KPUMAX ALPMIN ALPMAX CAMMIN CAMMAX"
).split()

#: Every key a Magic Formula 6.1 evaluation needs.
MF61_REQUIRED: tuple[str, ...] = tuple(_OPERATING + _SCALING + _LONG + _LAT + _ALIGN)
#: Names of the dimensionless equation coefficients (learnable in a physics decoder).
MF61_COEFFICIENTS: tuple[str, ...] = tuple(_LONG + _LAT + _ALIGN)

# Scaling factors that older files may omit; TNO and MFeval default them to 1.
_DEFAULT_ONE = set(_SCALING)
# Coefficients that some MF 6.1 files omit; their neutral value is 0.
_DEFAULT_ZERO = {"PPX1", "PPX2", "PPX3", "PPX4", "PPY1", "PPY2", "PPY3", "PPY4", "PPY5",
                 "PPZ1", "PPZ2", "SSZ1", "SSZ2", "SSZ3", "SSZ4", "PKY6", "PKY7", "PEY5",
                 "QBZ4", "QBZ5"}

_SI_UNITS = {"LENGTH": "meter", "FORCE": "newton", "ANGLE": "radians", "MASS": "kg",
             "TIME": "second"}
_UNIT_ALIASES = {"meter": {"meter", "m", "metre"}, "newton": {"newton", "n"},
                 "radians": {"radians", "radian", "rad"}, "kg": {"kg", "kilogram"},
                 "second": {"second", "s", "sec"}}

_LINE = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*=\s*(.*?)\s*$")


@dataclass(frozen=True)
class TireParams:
    """Magic Formula tire properties read from a ``.tir`` file.

    ``values`` maps upper-case keys to numbers (all numeric keys of the file, defaults
    filled in); ``strings`` holds the quoted values (``TYRESIDE``, ``FILE_TYPE``...).
    ``fittyp`` is the Magic Formula version (61 for MF 6.1). ``source`` names the file and
    ``sha256`` its content, so that data sets can record which tire made them. ``tables``
    maps a section holding a table (``SHAPE``) to its header and rows.
    """

    values: Mapping[str, float]
    strings: Mapping[str, str] = field(default_factory=dict)
    fittyp: int = 61
    source: str = "<memory>"
    sha256: str = ""
    tables: Mapping[str, tuple[str, tuple[tuple[float, ...], ...]]] = field(default_factory=dict)

    def __getitem__(self, key: str) -> float:
        try:
            return self.values[key]
        except KeyError:
            raise KeyError(f"tire parameter {key!r} is not in {self.source}") from None

    def __contains__(self, key: object) -> bool:
        return key in self.values

    @property
    def fnomin(self) -> float:
        """Nominal wheel load FNOMIN in N."""
        return self.values["FNOMIN"]

    @property
    def unloaded_radius(self) -> float:
        """Free tire radius R0 in m."""
        return self.values["UNLOADED_RADIUS"]

    def with_values(self, **overrides: float) -> TireParams:
        """A copy with some numeric values replaced (e.g. ``LMUX=0.5``)."""
        unknown = [k for k in overrides if k not in self.values]
        if unknown:
            raise KeyError(f"unknown tire parameters {unknown} for {self.source}")
        return replace(self, values={**self.values, **{k: float(v) for k, v in overrides.items()}})


def _strip_comment(text: str) -> str:
    # '$' starts a comment unless inside a quoted string.
    out, quote = [], None
    for ch in text:
        if quote:
            out.append(ch)
            if ch == quote:
                quote = None
        elif ch in "'\"":
            quote = ch
            out.append(ch)
        elif ch == "$":
            break
        else:
            out.append(ch)
    return "".join(out).strip()


def parse_tir(text: str, source: str = "<string>") -> TireParams:
    """Parse the text of a ``.tir`` file; raise :class:`TirError` naming key, line and file."""
    values: dict[str, float] = {}
    strings: dict[str, str] = {}
    units: dict[str, tuple[str, int]] = {}
    lines: dict[str, int] = {}
    tables: dict[str, tuple[str, list[tuple[float, ...]]]] = {}
    section = ""
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip().lstrip("\ufeff")
        if not line or line.startswith("$") or line.startswith("!"):
            continue
        if line.startswith("["):
            if not line.endswith("]") and "]" not in line:
                raise TirError(f"{source}:{lineno}: unterminated section header {line!r}")
            section = line[1 : line.index("]")].strip().upper()
            continue
        if _table_line(_strip_comment(line), section, tables, source, lineno):
            continue
        m = _LINE.match(_strip_comment(line))
        if m is None:
            raise TirError(f"{source}:{lineno}: expected 'KEY = value', got {line!r}")
        key, value = m.group(1).upper(), m.group(2)
        seen = units if section == "UNITS" else lines
        if key in seen:
            first = seen[key][1] if section == "UNITS" else seen[key]
            raise TirError(f"{source}:{lineno}: duplicate key {key} (first at line {first}); "
                           "keep one of them")
        if section == "UNITS":
            units[key] = (value.strip("'\"").strip().lower(), lineno)
            continue
        if len(value) >= 2 and value[0] == value[-1] and value[0] in "'\"":
            strings[key] = value[1:-1].strip()
        else:
            try:
                values[key] = float(value)
            except ValueError:
                raise TirError(
                    f"{source}:{lineno}: value of {key} is not a number: {value!r}"
                ) from None
        lines[key] = lineno
    for quantity, (unit, lineno) in units.items():
        si = _SI_UNITS.get(quantity)
        if si is not None and unit not in _UNIT_ALIASES[si]:
            raise TirError(
                f"{source}:{lineno}: {quantity} unit is {unit!r}; only SI units are supported "
                f"({quantity} = '{si}'). Convert the file to SI first."
            )
    for key in _DEFAULT_ONE:
        values.setdefault(key, 1.0)
    for key in _DEFAULT_ZERO:
        values.setdefault(key, 0.0)
    if "FITTYP" not in values:
        raise TirError(f"{source}: required key FITTYP ([MODEL] section) is missing")
    fittyp = int(values["FITTYP"])
    if fittyp not in (61, 62):
        raise TirError(
            f"{source}:{lines['FITTYP']}: FITTYP = {fittyp}; only Magic Formula 6.1/6.2 "
            "files (FITTYP 61 or 62) are supported"
        )
    values.setdefault("INFLPRES", values.get("NOMPRES", float("nan")))
    missing = [k for k in MF61_REQUIRED if k not in values]
    if missing:
        raise TirError(f"{source}: required key(s) missing: {', '.join(missing)}")
    if values["FNOMIN"] <= 0:
        raise TirError(f"{source}:{lines['FNOMIN']}: FNOMIN must be > 0, got {values['FNOMIN']}")
    digest = hashlib.sha256(text.encode()).hexdigest()
    return TireParams(values=values, strings=strings, fittyp=fittyp, source=source, sha256=digest,
                      tables={k: (head, tuple(rows)) for k, (head, rows) in tables.items()})


def _table_line(line: str, section: str, tables: dict, source: str, lineno: int) -> bool:
    """Take ``line`` into ``section``'s table when it is one's ``{header}`` or a row of
    numbers after one (True), or leave it to the ``KEY = value`` reader (False)."""
    if line.startswith("{"):
        if not line.endswith("}"):
            raise TirError(f"{source}:{lineno}: unterminated table header {line!r}")
        if section in tables:
            raise TirError(f"{source}:{lineno}: a second table in [{section}] (the first at "
                           f"its header {tables[section][0]!r}); keep one")
        tables[section] = (line[1:-1].strip(), [])
        return True
    try:
        row = tuple(float(x) for x in line.split())
    except ValueError:
        return False
    if section not in tables:
        raise TirError(f"{source}:{lineno}: a row of numbers {line!r} outside a table (a "
                       "table starts with a {header} line)")
    tables[section][1].append(row)
    return True


def read_tir(path: str | Path) -> TireParams:
    """Read a ``.tir`` file (LF or CRLF line endings)."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise TirError(f"cannot read tire file {path}: {exc.strerror}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")  # some tools write degree signs in comments
    params = parse_tir(text, source=str(path))
    # Hash the bytes so that a CRLF copy is recorded as a different file.
    return replace(params, sha256=hashlib.sha256(raw).hexdigest())


def default_tire_path() -> Path:
    """Path of the shipped MF 6.1 sample tire (MFeval's, BSD-3-Clause)."""
    tires = resources.files("rfe_pyro.physics") / "tires"
    return Path(str(tires / "MagicFormula61_Parameters.tir"))
