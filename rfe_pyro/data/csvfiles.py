"""CSV files as loggers and spreadsheets write them: the text encoding, the field separator
and the decimal mark found from the file itself (a comma and a point; a semicolon or a tab
with decimal commas, as European spreadsheets export; UTF-8, UTF-16 as a spreadsheet's
"Unicode text", or Windows' cp1252), and the strict reading that refuses what pandas would
accept silently.

The encoding: UTF-16 where the file starts with its byte-order mark, or without one where
its first bytes pair each character with a zero byte, as ASCII text in UTF-16 does (a file
with zero bytes otherwise is no text, and refused); UTF-8 (a BOM or none)
where its first :data:`ENCODING_BYTES` bytes decode as UTF-8; else cp1252 (Windows' Western
code page, which a logger's degree sign or umlaut in a column name comes in), or Latin-1
where cp1252 has no character for a byte. A later byte that does not decode is refused in
one line.

The rule (:func:`sniff_csv`), on the header and the first :data:`SNIFF_LINES` lines: the
separator of :data:`SEPARATORS` that splits the header into the most fields, where more than
half of those lines have as many (a comma where none splits the header; a broken row is left
for the strict reader to name); where it is not a comma, numbers written with a decimal
comma (``0,25``) and none with a point make the decimal mark a comma. Numbers with both
marks (``1.234,5``: a thousands separator) and a file whose numbers use both marks are
refused in one line, since no reading of them is safe.

A CSV compressed as loggers and archives keep it (``log.csv.gz``, ``.bz2``, ``.xz``, or a
``.zip`` holding one CSV) is read as it is, by the name's last suffix
(:data:`COMPRESSIONS`, :func:`open_bytes`): every reader opens the file through it, so the
rules above judge the text inside; a file that does not decompress is refused in one line.
"""

from __future__ import annotations

import bz2
import csv
import gzip
import io
import itertools
import lzma
import re
import zipfile
import zlib
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager, nullcontext
from dataclasses import dataclass, replace
from pathlib import Path
from typing import IO

import numpy as np
import pandas as pd

from rfe_pyro.data.validation import DECIMAL_COMMA, DataError

__all__ = ["CsvFormat", "SEPARATORS", "ENCODINGS", "ENCODING_BYTES", "SNIFF_LINES",
           "CSV_SUFFIXES", "COMPRESSIONS", "compression_of", "open_bytes", "open_text",
           "TABLE_OUTPUTS", "table_output_format", "output_compression", "create_text",
           "sniff_csv", "sniff_encoding", "check_marks", "check_csv_header", "csv_rows",
           "frame_names", "read_csv_strict", "undecodable"]

#: the field separators a CSV may use, the first the default
SEPARATORS = (",", ";", "\t")
#: the lines after the header that the separator and the decimal mark are judged on
SNIFF_LINES = 200
#: the text encodings a CSV is read in, the first the default
ENCODINGS = ("utf-8-sig", "utf-16", "utf-16-le", "utf-16-be", "cp1252", "latin-1")
#: the bytes the encoding is judged on
ENCODING_BYTES = 1 << 16
#: the suffixes of a CSV file's name (before a compression's)
CSV_SUFFIXES = (".csv", ".txt")
#: the compressions a CSV is read in, by its name's last suffix
COMPRESSIONS = {".gz": "gzip", ".bz2": "bz2", ".xz": "xz", ".zip": "zip"}
#: what a damaged or mislabelled compressed file raises while it is read
_DECOMPRESS_ERRORS = (EOFError, OSError, lzma.LZMAError, zipfile.BadZipFile, zlib.error)
#: the first bytes of files that are taken for a CSV, and what they are
_BINARY = {b"PAR1": "a Parquet file (name it .parquet to read it)",
           b"PK\x03\x04": "a ZIP archive, as an Excel workbook is (export the sheet as CSV, "
                          "or name a ZIP of one CSV .zip)",
           b"\x1f\x8b": "gzip-compressed (name it .csv.gz to read it)",
           b"BZh": "bzip2-compressed (name it .csv.bz2 to read it)",
           b"\xfd7zXZ\x00": "xz-compressed (name it .csv.xz to read it)",
           b"\x28\xb5\x2f\xfd": "zstd-compressed (decompress it: zstd -d)",
           b"7z\xbc\xaf\x27\x1c": "a 7-Zip archive (extract the CSV from it)"}
_NAMES = {",": "comma", ";": "semicolon", "\t": "tab"}
_EXP = r"(?:[eE][+-]?\d+)?"
_POINT_NUMBER = re.compile(rf"^\s*[+-]?(?:\d+\.\d*|\.\d+){_EXP}\s*$")
_BOTH_MARKS = re.compile(rf"^\s*[+-]?\d[\d.]*\.[\d.]*,\d*{_EXP}\s*$|"
                         rf"^\s*[+-]?\d[\d,]*,[\d,]*\.\d*{_EXP}\s*$")


@dataclass(frozen=True)
class CsvFormat:
    """How a CSV writes its fields: ``sep`` between them (one of :data:`SEPARATORS`),
    ``decimal``, the mark in its numbers ("." or ","; a comma only where ``sep`` is not),
    and ``encoding``, its text's (one of :data:`ENCODINGS`)."""

    sep: str = ","
    decimal: str = "."
    encoding: str = ENCODINGS[0]
    #: lines before the header: comments ("# logger v1.2") and a spreadsheet's "sep=;"
    skip: int = 0
    #: a space after each separator ("t, kappa, alpha"), not part of the fields
    spaces: bool = False
    #: the file's compression (one of :data:`COMPRESSIONS`' values; None: none)
    compression: str | None = None
    #: a line of units under the header, as (column, unit) pairs in the header's order (no
    #: line: empty); read past, its units checked by :mod:`rfe_pyro.data.units_line`
    units: tuple[tuple[str, str], ...] = ()

    def __post_init__(self) -> None:
        if self.compression is not None and self.compression not in COMPRESSIONS.values():
            raise ValueError(f"compression must be None or one of "
                             f"{tuple(COMPRESSIONS.values())!r}, got {self.compression!r}")
        if isinstance(self.skip, bool) or not isinstance(self.skip, int) or self.skip < 0:
            raise ValueError(f"skip must be an int >= 0, got {self.skip!r}")
        if self.sep not in SEPARATORS:
            raise ValueError(f"sep must be one of {SEPARATORS!r}, got {self.sep!r}")
        if self.decimal not in (".", ","):
            raise ValueError(f"decimal must be '.' or ',', got {self.decimal!r}")
        if self.sep == self.decimal:
            raise ValueError("a comma cannot be both the separator and the decimal mark")
        if self.encoding not in ENCODINGS:
            raise ValueError(f"encoding must be one of {ENCODINGS!r}, got {self.encoding!r}")

    @property
    def is_default(self) -> bool:
        return self == CsvFormat()

    def describe(self) -> str:
        """``"semicolon-separated, decimal commas"`` (``", in cp1252"`` where not UTF-8)."""
        mark = "decimal commas" if self.decimal == "," else "decimal points"
        text = "" if self.encoding == ENCODINGS[0] else f", in {self.encoding}"
        if self.spaces:
            text += ", a space after each separator"
        if self.skip:
            text += f", its header on line {self.skip + 1}"
        if self.units:
            text += ", a line of units under its header"
        if self.compression:
            text += f", {self.compression}-compressed"
        return f"{_NAMES[self.sep]}-separated, {mark}{text}"

    def to_dict(self) -> dict:
        """The format's settings (``skip`` and ``spaces`` where they are not the default)."""
        d = {"sep": self.sep, "decimal": self.decimal, "encoding": self.encoding}
        if self.skip:
            d["skip"] = self.skip
        if self.spaces:
            d["spaces"] = True
        if self.compression:
            d["compression"] = self.compression
        if self.units:
            d["units"] = dict(self.units)
        return d

    def reader_options(self) -> dict:
        """The format as pandas' ``read_csv`` takes it, on the file opened by
        :func:`open_bytes` (which decompresses)."""
        skip = [*range(self.skip), self.skip + 1] if self.units else self.skip
        return {"sep": self.sep, "decimal": self.decimal, "encoding": self.encoding,
                "skiprows": skip, "skipinitialspace": self.spaces}


def compression_of(path: str | Path) -> str | None:
    """The compression of a CSV by its name's last suffix (:data:`COMPRESSIONS`; None where
    that suffix names none)."""
    return COMPRESSIONS.get(Path(path).suffix.lower())


@contextmanager
def open_bytes(path: str | Path, compression: str | None = None,
               source: str | None = None) -> Iterator[io.BufferedIOBase]:
    """The bytes of the file at ``path``, decompressed (``compression``, of
    :data:`COMPRESSIONS`' values; a ZIP archive must hold one CSV, by its name). What the
    body reads of a file that does not decompress (damaged, cut short, or not of the
    compression its name says) is refused in one line (:class:`DataError`)."""
    source = source or str(path)
    if compression is None:
        with open(path, "rb") as f:
            yield f
        return
    try:
        if compression == "zip":
            with zipfile.ZipFile(path) as z, z.open(_zip_member(z, source)) as f:
                yield f
        else:
            opener = {"gzip": gzip.open, "bz2": bz2.open, "xz": lzma.open}[compression]
            with opener(path, "rb") as f:
                yield f
    except _DECOMPRESS_ERRORS as exc:
        raise DataError(f"{source}: does not decompress as {compression} ({exc}); the file "
                        "is damaged or cut short, or not what its name says") from None


#: the table outputs an estimate writes, by their names' endings: Parquet, CSV, and CSV
#: compressed by a stream compression (written chunk by chunk, as a ZIP cannot be)
TABLE_OUTPUTS = (".parquet", ".csv", ".csv.gz", ".csv.bz2", ".csv.xz")
#: a stream compression's writer over an open binary file, which it leaves open, at the
#: level its command-line tool uses by default (gzip 6: the ratio of Python's default 9 at
#: twice its speed on an estimate's CSV, 10.5 against 4.9 MB/s; bzip2 9; xz 6, which
#: compresses at 0.6 MB/s there, slower than the estimates come); gzip's header without a
#: time or a file name, so that the same table gives the same bytes
_COMPRESSORS = {"gzip": lambda raw: gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0,
                                                  compresslevel=6),
                "bz2": lambda raw: bz2.BZ2File(raw, "wb"),
                "xz": lambda raw: lzma.LZMAFile(raw, "wb")}


def table_output_format(path: str | Path) -> str:
    """The format of a table output's name, one of :data:`TABLE_OUTPUTS` (``out.CSV.GZ`` is
    ``.csv.gz``); a name of none is refused in one line that names the formats."""
    low = Path(path).name.lower()
    for fmt in sorted(TABLE_OUTPUTS, key=len, reverse=True):
        if low.endswith(fmt) and len(low) > len(fmt):
            return fmt
    last = Path(low).suffix
    if last == ".zip":
        why = "a ZIP archive is not written chunk by chunk: use .csv.gz"
    elif last in COMPRESSIONS and Path(Path(low).stem).suffix == ".parquet":
        why = "Parquet compresses its own columns: use .parquet"
    else:
        why = f"use {', '.join(TABLE_OUTPUTS)}"
    raise DataError(f"{path}: unknown output format {last or '(no suffix)'!r}; {why}")


def output_compression(fmt: str) -> str | None:
    """The compression of a :data:`TABLE_OUTPUTS` format (None: none)."""
    return COMPRESSIONS.get(Path(fmt).suffix) if fmt.count(".") > 1 else None


class _CompressedText(io.TextIOWrapper):
    """Text written through a compressor into a file; closing it closes both."""

    def __init__(self, raw: io.BufferedIOBase, compression: str) -> None:
        super().__init__(_COMPRESSORS[compression](raw), encoding="utf-8", newline="")
        self._raw = raw

    def close(self) -> None:
        try:
            super().close()  # the compressor's last block first
        finally:
            self._raw.close()


def create_text(path: str | Path, compression: str | None = None) -> io.TextIOBase:
    """A new text file at ``path`` to write a CSV into: UTF-8, line ends as written,
    compressed with ``compression`` (``gzip``, ``bz2`` or ``xz``; None: none)."""
    if compression is None:
        return open(path, "w", encoding="utf-8", newline="")
    return _CompressedText(open(path, "wb"), compression)


def _zip_member(z: zipfile.ZipFile, source: str) -> zipfile.ZipInfo:
    """The one CSV a ZIP archive holds."""
    files = [i for i in z.infolist() if not i.is_dir()]
    csvs = [i for i in files if Path(i.filename).suffix.lower() in CSV_SUFFIXES]
    if len(csvs) != 1:
        names = ", ".join(i.filename for i in files[:5]) or "nothing"
        raise DataError(f"{source}: a ZIP archive is read where it holds one CSV, this one "
                        f"holds {names}; extract the log and give it")
    return csvs[0]


@contextmanager
def open_text(path: str | Path, fmt: CsvFormat, source: str | None = None,
              ) -> Iterator[io.TextIOBase]:
    """The text of the CSV at ``path`` in its format (decompressed, decoded, lines as
    written: the csv module's ``newline=""``)."""
    with open_bytes(path, fmt.compression, source) as b, \
            io.TextIOWrapper(b, encoding=fmt.encoding, newline="") as f:
        yield f


def sniff_encoding(path: str | Path, compression: str | None = None) -> str:
    """The text encoding of the file at ``path`` (decompressed) by the module's rule."""
    with open_bytes(path, compression) as f:
        head = f.read(ENCODING_BYTES)
    if head.startswith((b"\xff\xfe", b"\xfe\xff")):
        return "utf-16"
    for magic, what in _BINARY.items():
        if head.startswith(magic):
            inside = " (inside its compression)" if compression else ""
            raise DataError(f"{path}: is {what}{inside}, not a CSV")
    if b"\x00" in head:  # valid UTF-8, and in no text file but UTF-16's
        return _utf16_without_bom(path, head)
    try:
        head.decode("utf-8")
    except UnicodeDecodeError as exc:
        if exc.start < len(head) - 3:  # not a character cut at the end of the bytes read
            try:
                head.decode("cp1252")
            except UnicodeDecodeError:
                return "latin-1"
            return "cp1252"
    return ENCODINGS[0]


def _utf16_without_bom(path: str | Path, head: bytes) -> str:
    """UTF-16 without its byte-order mark, by the side of each byte pair that is zero (the
    high byte of ASCII and Latin-1 characters: the second in little-endian); a file whose
    zero bytes follow no such rule is refused."""
    pairs = np.frombuffer(head[: len(head) // 2 * 2], np.uint8).reshape(-1, 2)
    zero = (pairs == 0).mean(0)
    for side, encoding in ((1, "utf-16-le"), (0, "utf-16-be")):
        if zero[side] > 0.9 and zero[1 - side] < 0.1:
            return encoding
    raise DataError(f"{path}: holds zero bytes, which no text file does (a binary file, or "
                    "a spreadsheet's own format?); export the log as CSV (or give a .parquet "
                    "file)")


def undecodable(source: str, fmt: CsvFormat, exc: UnicodeDecodeError) -> DataError:
    """The one-line refusal of a byte that the file's encoding (found from its start) does
    not decode."""
    return DataError(f"{source}: a byte the file's encoding ({fmt.encoding}, as its first "
                     f"{ENCODING_BYTES:,} bytes read) does not decode ({exc.reason}); save "
                     "the file as UTF-8")


def _lines(path: Path, fmt: CsvFormat) -> list[str]:
    with open_text(path, fmt) as f:
        return list(itertools.islice(f, SNIFF_LINES + 1))


def _separator(lines: list[str]) -> str:
    best, most = SEPARATORS[0], 1
    for sep in SEPARATORS:
        rows = [r for r in csv.reader(lines, delimiter=sep) if r]
        if not rows or len(rows[0]) <= most:
            continue
        agree = sum(len(r) == len(rows[0]) for r in rows[1:])
        if 2 * agree > len(rows) - 1:  # a broken row is the reader's to name, not a vote
            best, most = sep, len(rows[0])
    return best


def sniff_csv(path: str | Path, source: str | None = None) -> CsvFormat:
    """The encoding, separator and decimal mark of the CSV at ``path`` by the module's rule;
    refuses (:class:`DataError`, naming the file's line) numbers written with both marks and
    files whose numbers mix decimal points and decimal commas."""
    path = Path(path)
    source = source or str(path)
    packed = compression_of(path)
    encoding = sniff_encoding(path, packed)
    try:
        lines = _lines(path, CsvFormat(encoding=encoding, compression=packed))
    except UnicodeDecodeError as exc:  # a UTF-16 mark on text that is not
        raise undecodable(source, CsvFormat(encoding=encoding), exc) from None
    skip, given = _preamble(lines, source)
    lines = lines[skip:]
    sep = given or _separator(lines)
    spaces = _spaces_after(lines[0] if lines else "", sep)
    if sep == ",":
        fmt = CsvFormat(encoding=encoding, skip=skip, spaces=spaces, compression=packed)
        return replace(fmt, units=_units_line(lines, fmt, source))
    comma = point = None
    for n, row in enumerate(csv.reader(lines[1:], delimiter=sep, skipinitialspace=spaces),
                            start=skip + 2):
        for value in row:
            if _BOTH_MARKS.match(value):
                mark = "." if value.rfind(",") > value.rfind(".") else ","
                raise DataError(f"{source}, line {n}: the number {value!r} has a thousands "
                                f"separator; write numbers without one "
                                f"({value.strip()!r} as {value.strip().replace(mark, '')!r})")
            if comma is None and DECIMAL_COMMA.match(value):
                comma = (n, value)
            elif point is None and _POINT_NUMBER.match(value):
                point = (n, value)
    if comma and point:
        raise DataError(f"{source}: its numbers mix decimal commas (line {comma[0]}: "
                        f"{comma[1]!r}) and decimal points (line {point[0]}: {point[1]!r}); "
                        "write them all with one mark")
    fmt = CsvFormat(sep, "," if comma else ".", encoding, skip, spaces, packed)
    return replace(fmt, units=_units_line(lines, fmt, source))


#: how loggers write a missing value (a first row of dropouts is no line of units)
_MISSING = {"", "na", "n/a", "nan", "-nan", "null", "none", "#n/a", "#na", "<na>", "nat"}


def _is_number(value: str, decimal: str) -> bool:
    try:
        float(value.replace(decimal, ".") if decimal != "." else value)
    except ValueError:
        return False
    return True


def _units_line(lines: list[str], fmt: CsvFormat, source: str) -> tuple[tuple[str, str], ...]:
    """The line of units under the header ("s,-,rad,N"), as loggers write it, as (column,
    unit) pairs (none: empty): a line with text where the next line has numbers, in more of
    those fields than it has numbers (a unit may be written "1"; most fields may be blank).
    Until stop 59 it was refused; read as data it is refused at its first field.
    A line like it with a field more or fewer than the header is refused."""
    data = [line for line in lines[2:] if line.strip()][:1]  # pandas reads past blank lines
    rows = list(csv.reader(lines[:2] + data, delimiter=fmt.sep, skipinitialspace=fmt.spaces))
    if len(rows) < 3 or len(rows[1]) != len(rows[2]):
        return ()
    header, units, first = rows
    numeric = [i for i, v in enumerate(first) if _is_number(v, fmt.decimal)]
    numbers = sum(_is_number(units[i], fmt.decimal) for i in numeric)
    text = sum(units[i].strip().lower() not in _MISSING
               and not _is_number(units[i], fmt.decimal) for i in numeric)
    if text == 0 or text <= numbers:  # a row of dropouts, or a row with a stray text
        return ()
    if len(header) != len(units):
        raise DataError(f"{source}, line {fmt.skip + 2}: a line of units under the header "
                        f"with {len(units)} fields, the header has {len(header)}; give each "
                        "column its unit (or a blank)")
    return tuple((name.strip(), unit.strip()) for name, unit in zip(header, units, strict=True))


#: a spreadsheet's first line naming the separator (Excel reads and writes it)
_SEP_LINE = re.compile(r"^sep=(.)\s*$")


def _preamble(lines: list[str], source: str) -> tuple[int, str | None]:
    """The lines before a CSV's header (comments starting with "#", a spreadsheet's
    "sep=X" line) and the separator that line names (None: none named). A header written
    as a comment ("# t,kappa,...", its next line numbers) is refused: the names would be
    lost."""
    skip, sep = 0, None
    for line in lines:
        if line.lstrip().startswith("#"):
            skip += 1
        elif (m := _SEP_LINE.match(line.lstrip("\ufeff"))) is not None and skip == 0:
            sep = m.group(1) if m.group(1) in SEPARATORS else None
            if sep is None:
                raise DataError(f"{source}, line 1: names the separator {m.group(1)!r}; "
                                f"a CSV here is separated by {', '.join(map(repr, SEPARATORS))}")
            skip += 1
        else:
            break
    if skip and skip < len(lines) and _is_header(lines[skip - 1].lstrip().lstrip("#"),
                                                 lines[skip], sep):
        raise DataError(f"{source}, line {skip}: the header is written as a comment "
                        f"({lines[skip - 1].strip()[:40]!r}, and line {skip + 1} holds "
                        "numbers); remove its '#'")
    return skip, sep


def _is_header(comment: str, line: str, sep: str | None) -> bool:
    """Whether a comment line is the header of the line after it: as many fields (more
    than one), names where that line has numbers."""
    sep = sep or _separator([comment, line])
    names, values = (next(csv.reader([x], delimiter=sep), []) for x in (comment, line))
    if len(names) < 2 or len(names) != len(values):
        return False
    numbers = [i for i, v in enumerate(values) if _is_number(v, ".") or _is_number(v, ",")]
    return bool(numbers) and not any(_is_number(names[i], ".") for i in numbers)


def _spaces_after(header: str, sep: str) -> bool:
    """Whether each of the header's separators is followed by a space ("t, kappa"; a
    tab-separated file's fields are not looked into)."""
    if sep == "\t":
        return False
    fields = next(csv.reader([header], delimiter=sep), [])
    return len(fields) > 1 and all(f[:1] in (" ", "\t") and f.strip() for f in fields[1:])


def check_marks(df: pd.DataFrame, fmt: CsvFormat, source: str, first_row: int = 1) -> None:
    """Refuse a number written with the other decimal mark than the file's (or with both)
    past the lines :func:`sniff_csv` judged, naming its row (``first_row``: the file's
    1-based data row of ``df``'s first) and column: such a column is read as text. A
    comma-separated file's quoted decimal comma is left to the finite-number check, which
    names it."""
    if fmt.sep == "," and fmt.decimal == ".":
        return
    other = DECIMAL_COMMA if fmt.decimal == "." else _POINT_NUMBER
    for c in df.columns:
        if pd.api.types.is_numeric_dtype(df[c]):
            continue
        text = df[c].astype(str)
        # only values with the other mark can be such a number: a text column costs one scan
        marked = np.flatnonzero(text.str.contains("," if fmt.decimal == "." else ".",
                                                  regex=False).to_numpy(dtype=bool))
        text = text.iloc[marked]
        bad = marked[(text.str.match(other.pattern) | text.str.match(_BOTH_MARKS.pattern))
                     .to_numpy(dtype=bool)]
        if bad.size:
            v = df[c].astype(str).iloc[bad[0]]
            mine = "commas" if fmt.decimal == "," else "points"
            raise DataError(f"{source}, row {first_row + bad[0]}, column {c!r}: the number "
                            f"{v!r} is not written as the file's first lines write numbers "
                            f"({fmt.describe()}); write them all with decimal {mine} and "
                            "no thousands separator")


def check_csv_header(header: list[str] | None, source: str, line: int = 1) -> list[str]:
    """A CSV's header row (the file's ``line``), refused when absent or when a column name
    repeats (names are read without the spaces around them: :func:`frame_names`)."""
    from collections import Counter

    if not header:
        raise DataError(f"{source}: the file is empty")
    dups = [c for c, n in Counter(c.strip() for c in header).items() if n > 1]
    if dups:
        raise DataError(f"{source}, line {line}: duplicate column name(s) "
                        f"{', '.join(map(repr, dups))}; rename them so each is unique")
    return header


def frame_names(df: pd.DataFrame) -> pd.DataFrame:
    """``df`` (read from a CSV) with its column names without the spaces around them
    (``kappa ``, `` alpha``: a header padded as fixed-width exports and loggers pad it, or
    every line ending in spaces), in place."""
    df.columns = [c.strip() for c in df.columns]
    return df


def csv_rows(f, fmt: CsvFormat):
    """The rows of the open CSV ``f`` from its header on, in its format (the lines before
    the header read past; a row's file line is ``fmt.skip`` + the reader's ``line_num``)."""
    for _ in range(fmt.skip):
        f.readline()
    return csv.reader(f, delimiter=fmt.sep, skipinitialspace=fmt.spaces)


def _two_passes(path: str | Path, fmt: CsvFormat, source: str,
                ) -> Callable[[], AbstractContextManager[IO[bytes]]]:
    """An opener of the file's bytes for the strict reader's two passes: the file itself,
    or a compressed file's bytes decompressed once into memory (decompressing is most of the
    time: 1 million rows from .bz2 read in 5.6 s so, 10.8 s decompressed twice, 1.5 s
    plain)."""
    if fmt.compression is None:
        return lambda: open(path, "rb")
    with open_bytes(path, fmt.compression, source) as b:
        data = b.read()
    return lambda: nullcontext(io.BytesIO(data))


def read_csv_strict(path: str | Path, source: str | None = None) -> pd.DataFrame:
    """Read a CSV in its own format (:func:`sniff_csv`), refusing what pandas would accept
    silently: an empty or header-only file, duplicate column names, and rows with more or
    fewer fields than the header (which shift columns). The format found is the frame's
    ``attrs["csv"]``."""
    source = source or str(path)
    fmt = sniff_csv(path, source)
    passes = _two_passes(path, fmt, source)
    try:
        with passes() as b, io.TextIOWrapper(b, encoding=fmt.encoding, newline="") as f:
            reader = csv_rows(f, fmt)
            header = check_csv_header(next(reader, None), source, fmt.skip + 1)
            if fmt.units:
                next(reader, None)
            rows = 0
            for row in reader:
                if not row:
                    continue
                rows += 1
                if len(row) != len(header):
                    raise DataError(f"{source}, line {fmt.skip + reader.line_num}: "
                                    f"{len(row)} fields, "
                                    f"the header has {len(header)}; fix that row (a stray "
                                    f"{_NAMES[fmt.sep]} or a missing value shifts the "
                                    "columns)")
    except UnicodeDecodeError as exc:
        raise undecodable(source, fmt, exc) from None
    if rows == 0:
        raise DataError(f"{source}: only a header, no data rows")
    with passes() as f:
        df = frame_names(pd.read_csv(f, **fmt.reader_options()))
    check_marks(df, fmt, source)
    df.attrs["csv"] = fmt.to_dict()
    return df
