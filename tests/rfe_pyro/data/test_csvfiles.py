"""CSV files in their own encoding, separator and decimal mark: every format a spreadsheet or
logger writes reads to the same table, chunk by chunk too; what no reading makes safe is
refused in one line."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from rfe_pyro.data.csvfiles import (
    ENCODING_BYTES,
    SNIFF_LINES,
    CsvFormat,
    read_csv_strict,
    sniff_csv,
    sniff_encoding,
)
from rfe_pyro.data.io import load_table
from rfe_pyro.data.logs import iter_log_chunks
from rfe_pyro.data.validation import DataError

REQUIRE = ("kappa", "alpha", "Fz", "Fx", "Fy")
FORMATS = [CsvFormat(), CsvFormat(";", ","), CsvFormat(";", "."), CsvFormat("\t", ","),
           CsvFormat("\t", "."), CsvFormat(";", ",", "cp1252"), CsvFormat("\t", ".", "utf-16"),
           CsvFormat(",", ".", "latin-1"), CsvFormat(";", ",", "utf-16-le"),
           CsvFormat(",", ".", "utf-16-be")]  # UTF-16 without its byte-order mark


def _table(n: int = 40) -> pd.DataFrame:
    rng = np.random.default_rng(1)
    kappa, alpha = rng.normal(0, 0.01, n), rng.normal(0, 0.02, n)
    fz = rng.uniform(2000, 6000, n)
    return pd.DataFrame({"run_id": np.repeat(["r1", "r2"], n // 2), "kappa": kappa,
                         "alpha": alpha, "Fz": fz, "Fx": 15 * fz * kappa,
                         "Fy": -12 * fz * alpha, "mu": 0.5, "Straße °C": 21.5})


def _write(df: pd.DataFrame, path: Path, fmt: CsvFormat) -> Path:
    path.write_bytes(df.to_csv(index=False, sep=fmt.sep, decimal=fmt.decimal)
                     .encode(fmt.encoding))
    return path


@pytest.mark.parametrize("fmt", FORMATS, ids=lambda f: f.describe())
def test_every_format_is_found_and_reads_to_the_same_table(fmt: CsvFormat,
                                                           tmp_path: Path) -> None:
    df = _table()
    if fmt.encoding == "latin-1":  # a byte cp1252 has no character for
        df = df.rename(columns={"Straße °C": "Straße \x81°C"})
    plain = load_table(_write(df, tmp_path / "plain.csv", CsvFormat()), require=REQUIRE)
    path = _write(df, tmp_path / "log.csv", fmt)
    assert sniff_csv(path) == fmt
    assert read_csv_strict(path).attrs["csv"] == fmt.to_dict()
    pd.testing.assert_frame_equal(load_table(path, require=REQUIRE), plain)
    chunks = list(iter_log_chunks(path, 7, REQUIRE))  # rows split over chunks
    assert len(chunks) == 6 and {c.csv for c in chunks} == {fmt}
    pd.testing.assert_frame_equal(pd.concat([c.rows for c in chunks], ignore_index=True),
                                  plain)


def test_a_file_of_whole_numbers_and_parquet_have_no_decimal_comma(tmp_path: Path) -> None:
    path = tmp_path / "ints.csv"
    path.write_text("a;b\n1;2\n3;4\n")
    assert sniff_csv(path) == CsvFormat(";", ".")
    df = _table()
    df.to_parquet(tmp_path / "log.parquet")
    assert next(iter_log_chunks(tmp_path / "log.parquet", 100, REQUIRE)).csv is None


def test_the_format_is_judged_on_the_first_lines_only(tmp_path: Path) -> None:
    # the other mark first seen after the sniffed lines is the reader's error, named there,
    # whole or in a later chunk
    for fmt, old, new in [(CsvFormat(";", ","), ",", "."), (CsvFormat(";", "."), ".", ",")]:
        path = _write(_table(2 * SNIFF_LINES), tmp_path / "log.csv", fmt)
        lines = path.read_text().splitlines()
        lines[SNIFF_LINES + 5] = lines[SNIFF_LINES + 5].replace(old, new, 1)  # data row 205
        path.write_text("\n".join(lines) + "\n")
        assert sniff_csv(path) == fmt
        message = (rf"row {SNIFF_LINES + 5}, column 'kappa': the number '-?0\{new}\d+' is "
                   rf"not written as the file's first lines write numbers \({fmt.describe()}\)")
        with pytest.raises(DataError, match=message):
            load_table(path, require=REQUIRE)
        with pytest.raises(DataError, match=message):
            list(iter_log_chunks(path, 64, REQUIRE))


@pytest.mark.parametrize("text, message", [
    ("kappa;alpha;Fz\n0,01;0.02;4000\n", r"line 2: '0,01'\) and decimal points \(line 2: "
                                         r"'0.02'\); write them all with one mark"),
    ("kappa;Fz\n0,01;4.000,5\n", r"line 2: the number '4.000,5' has a thousands separator; "
                                 r"write numbers without one \('4.000,5' as '4000,5'\)"),
    ("kappa\tFz\n0.01\t4,000.5\n", r"'4,000.5' as '4000.5'"),
    ("kappa;alpha;Fz;Fx;Fy\n0,01;0,02;4000;1;-1\n0,01;0,02;4000;1\n0,1;0,2;4000;1;-1\n",
     r"line 3: 4 fields, the header has 5; fix that row \(a stray semicolon"),
    ("kappa;alpha;Fz\n0,01;0,02\n0,01;0,02\n0,1;0,2;4000\n",  # most rows broken: a comma
     r"line 2: 3 fields, the header has 1; fix that row \(a stray comma"),
])
def test_numbers_no_reading_makes_safe_are_refused_naming_the_line(
        text: str, message: str, tmp_path: Path) -> None:
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(DataError, match=re.escape(str(path)) + ".*" + message):
        load_table(path, require=("kappa",))


def test_a_row_with_a_missing_field_is_named_in_its_own_separator(tmp_path: Path) -> None:
    path = _write(_table(), tmp_path / "log.csv", CsvFormat(";", ","))
    lines = path.read_text().splitlines()
    lines[3] = lines[3].rsplit(";", 1)[0] + ";;1"  # one field too many from line 4 on
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=r"line 4: 9 fields, the header has 8; fix that row "
                                        r"\(a stray semicolon"):
        load_table(path, require=REQUIRE)


def test_a_decimal_comma_in_a_comma_separated_file_is_named_with_the_fix(
        tmp_path: Path) -> None:
    path = tmp_path / "quoted.csv"
    path.write_text('kappa,alpha,Fz,Fx,Fy\n"0,01",0.02,4000,300,-500\n')
    with pytest.raises(DataError, match=r"row 1, column 'kappa': value '0,01' is not a finite "
                                        r"number; it has a decimal comma.*separate the fields "
                                        "with ';'"):
        load_table(path)
    # a time stamp without its date in t is named as one, with the fix; dates and times
    # are read (tests/rfe_pyro/data/test_log_layouts.py)
    for stamp in ("07:05:13,120", "7:05"):
        path.write_text(f'kappa,alpha,Fz,Fx,Fy,t\n0.01,0.02,4000,300,-500,"{stamp}"\n')
        with pytest.raises(DataError, match=rf"column 't': value '{stamp}' is not a finite "
                                            r"number; it is a time stamp without its date: "
                                            r"write t as a number of seconds"):
            load_table(path)
    # a word is not a decimal comma nor a time stamp: no hint
    path.write_text("kappa,alpha,Fz,Fx,Fy\nabc,0.02,4000,300,-500\n")
    with pytest.raises(DataError, match=r"value 'abc' is not a finite number$"):
        load_table(path)


def test_a_byte_the_encoding_found_does_not_decode_is_refused_in_one_line(
        tmp_path: Path) -> None:
    # UTF-8 by its first bytes, a cp1252 byte past them: whole or in chunks, one line
    df = _table(8000)
    assert len(df.to_csv(index=False).encode()) > 2 * ENCODING_BYTES
    path = _write(df, tmp_path / "log.csv", CsvFormat())
    raw = path.read_bytes()
    cut = raw.index(b"\n", ENCODING_BYTES + 100) + 1
    path.write_bytes(raw[:cut] + raw[cut:].replace(b"21.5", b"21.5\xb0", 1))
    assert sniff_encoding(path) == "utf-8-sig"
    message = r"a byte the file's encoding \(utf-8-sig, as its first 65,536 bytes read\) " \
              "does not decode .*; save the file as UTF-8$"
    with pytest.raises(DataError, match=message):
        load_table(path, require=REQUIRE)
    with pytest.raises(DataError, match=message):
        list(iter_log_chunks(path, 500, REQUIRE))
    # a UTF-16 mark before bytes that are not UTF-16
    path.write_bytes(b"\xff\xfe k\n")
    with pytest.raises(DataError, match=r"\(utf-16, as its first .* save the file as UTF-8"):
        load_table(path)


def test_a_file_that_is_no_text_is_refused_for_what_it_is(tmp_path: Path) -> None:
    # zero bytes in no UTF-16 pattern, a Parquet file or a workbook named .csv: one line
    # each, never a table of odd column names
    path = tmp_path / "log.csv"
    df = _table()
    for raw, what in [(bytes(range(256)) * 40, "holds zero bytes, which no text file does"),
                      (b"PAR1" + bytes(100), "is a Parquet file .name it .parquet"),
                      (b"PK\x03\x04" + bytes(100), "is a ZIP archive, as an Excel workbook")]:
        path.write_bytes(raw)
        with pytest.raises(DataError, match=f"^{path}: {what}"):
            load_table(path, require=REQUIRE)
    # the same guard passes text: UTF-16 written without a mark, whose every other byte is 0
    text = df.to_csv(index=False).encode("utf-16-le")
    assert text.count(0) > len(text) / 3
    path.write_bytes(text)
    assert sniff_encoding(path) == "utf-16-le"


def test_a_format_that_cannot_be_is_refused() -> None:
    with pytest.raises(ValueError, match="both the separator and the decimal mark"):
        CsvFormat(",", ",")
    with pytest.raises(ValueError, match="sep must be one of"):
        CsvFormat("|")
    assert CsvFormat(";", ",").describe() == "semicolon-separated, decimal commas"
    assert CsvFormat().is_default and not CsvFormat("\t").is_default
    assert CsvFormat(",", ".", "cp1252").describe() == "comma-separated, decimal points, in cp1252"
    with pytest.raises(ValueError, match="encoding must be one of"):
        CsvFormat(encoding="ascii")


@pytest.mark.parametrize("preamble, skip", [("# logger v1.2\n# 2026-05-01\n", 2),
                                            ("sep=;\n", 1), ("", 0)])
@pytest.mark.parametrize("spaces", [False, True])
def test_lines_before_the_header_and_spaces_after_separators_read_to_the_same_table(
        tmp_path: Path, preamble: str, skip: int, spaces: bool) -> None:
    # a logger's comment lines, a spreadsheet's "sep=;" line and "t, kappa, alpha" had been
    # read as a header of one column or names with a leading space (stop 58)
    df = _table()
    sep = ";" if preamble.startswith("sep=") else ","
    text = df.to_csv(index=False, sep=sep)
    if spaces:
        text = text.replace(sep, sep + " ")
    path = tmp_path / "log.csv"
    path.write_text(preamble + text)
    fmt = sniff_csv(path)
    assert (fmt.sep, fmt.skip, fmt.spaces) == (sep, skip, spaces)
    plain = load_table(_write(df, tmp_path / "plain.csv", CsvFormat()), require=REQUIRE)
    got = load_table(path, require=REQUIRE)
    pd.testing.assert_frame_equal(got, plain)
    chunks = list(iter_log_chunks(path, 7, REQUIRE))
    pd.testing.assert_frame_equal(pd.concat([c.rows for c in chunks], ignore_index=True),
                                  plain)
    # a broken row is named by its line in the file, the preamble counted
    lines = (preamble + text).splitlines(True)
    lines[skip + 3] = lines[skip + 3].rstrip("\n") + sep + "9\n"
    path.write_text("".join(lines))
    with pytest.raises(DataError, match=rf", line {skip + 4}: 9 fields, the header has 8"):
        load_table(path, require=REQUIRE)


def test_a_header_written_as_a_comment_or_an_odd_separator_line_is_refused(
        tmp_path: Path) -> None:
    text = _table().to_csv(index=False)
    path = tmp_path / "log.csv"
    path.write_text("# " + text)  # "# run_id,kappa,...": its names would be lost
    with pytest.raises(DataError, match=r"log.csv, line 1: the header is written as a "
                                        r"comment .*remove its '#'$"):
        sniff_csv(path)
    path.write_text("sep=|\n" + text)
    with pytest.raises(DataError, match=r"line 1: names the separator '\|'"):
        sniff_csv(path)
    path.write_text("# a comment\n" + text)  # the same names after a comment: read
    assert sniff_csv(path).skip == 1


@pytest.mark.parametrize("sep", [",", ";"])
def test_a_line_of_units_under_the_header_is_read_past_and_a_row_of_dropouts_is_not(
        tmp_path: Path, sep: str) -> None:
    df = _table()
    lines = df.to_csv(index=False, sep=sep, decimal="," if sep == ";" else ".").splitlines(True)
    units = ["-", "-", "rad", "N", "N", "N", "-", "degC"]
    path = tmp_path / "log.csv"
    path.write_text(lines[0] + sep.join(units) + "\n" + "".join(lines[1:]))
    fmt = sniff_csv(path)
    assert fmt.units == tuple(zip(df.columns, units, strict=True))
    assert fmt.to_dict()["units"]["alpha"] == "rad"
    assert "a line of units under its header" in fmt.describe()
    plain = tmp_path / "plain.csv"
    plain.write_text("".join(lines))
    pd.testing.assert_frame_equal(load_table(path, require=REQUIRE),
                                  load_table(plain, require=REQUIRE))
    dropout = sep.join(["r1", "n/a", "NaN", "", "NA", "null", "0" + ("," if sep == ";" else ".")
                        + "5", "21"]) + "\n"
    path.write_text(lines[0] + dropout + "".join(lines[1:]))
    sniff_csv(path)  # read; its values are the finite check's (or --invalid-rows skip's)
    with pytest.raises(DataError, match=r"row 1, column 'kappa'"):
        load_table(path, require=REQUIRE)
