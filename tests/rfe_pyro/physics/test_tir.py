from __future__ import annotations

import re
from pathlib import Path

import pytest

from rfe_pyro.physics.tir import MF61_REQUIRED, TirError, parse_tir, read_tir


def test_reads_shipped_tire(tire) -> None:
    assert tire.fittyp == 61
    assert tire.fnomin == 6752
    assert tire["PCX1"] == pytest.approx(1.5482)
    assert tire["LONGVL"] == pytest.approx(16.6)
    assert tire.strings["TYRESIDE"] == "RIGHT"
    assert all(k in tire for k in MF61_REQUIRED)
    assert len(tire.sha256) == 64


def test_crlf_and_lf_copies_agree(tire_path: Path, tmp_path: Path) -> None:
    text = tire_path.read_bytes().decode()
    lf = tmp_path / "lf.tir"
    crlf = tmp_path / "crlf.tir"
    lf.write_bytes(text.replace("\r\n", "\n").encode())
    crlf.write_bytes(text.replace("\r\n", "\n").replace("\n", "\r\n").encode())
    a, b = read_tir(lf), read_tir(crlf)
    assert dict(a.values) == dict(b.values)
    assert a.strings == b.strings
    assert a.sha256 != b.sha256  # the bytes differ, and data sets record the bytes


def test_comments_and_quoted_dollar() -> None:
    text = """[MODEL]
FITTYP = 61 $ version
NAME = 'a $ b'   $ comment after a string
$ a whole-line comment
"""
    with pytest.raises(TirError, match="missing"):
        parse_tir(text)
    try:
        parse_tir(text)
    except TirError as exc:
        assert "FNOMIN" in str(exc)


def _mutate(tire_path: Path, old: str, new: str) -> str:
    text = tire_path.read_text()
    assert old in text
    return text.replace(old, new, 1)


def test_unparsable_value_names_key_line_and_file(tire_path: Path) -> None:
    text = _mutate(tire_path, "PDX1                     =    1.1632", "PDX1 = 1.16x2")
    line = next(i for i, s in enumerate(text.splitlines(), 1) if s.startswith("PDX1 = 1.16x2"))
    with pytest.raises(TirError, match=rf"broken.tir:{line}: value of PDX1 is not a number"):
        parse_tir(text, source="broken.tir")


def test_missing_required_key_is_named(tire_path: Path) -> None:
    text = _mutate(tire_path, "PKY4                     =    2.7364", "")
    with pytest.raises(TirError, match="broken.tir: required key.*PKY4"):
        parse_tir(text, source="broken.tir")


def test_non_si_units_are_refused(tire_path: Path) -> None:
    text = _mutate(tire_path, "ANGLE                    =    'radians'", "ANGLE = 'degrees'")
    with pytest.raises(TirError, match="ANGLE unit is 'degrees'; only SI"):
        parse_tir(text, source="deg.tir")


def test_wrong_fittyp_and_garbage_line(tire_path: Path) -> None:
    with pytest.raises(TirError, match="FITTYP = 52"):
        parse_tir(_mutate(tire_path, "FITTYP                   =    61", "FITTYP = 52"))
    with pytest.raises(TirError, match=r":\d+: expected 'KEY = value'"):
        parse_tir(_mutate(tire_path, "[MODEL]", "[MODEL]\nthis is not a key value line"))


def test_unreadable_file(tmp_path: Path) -> None:
    with pytest.raises(TirError, match="cannot read tire file"):
        read_tir(tmp_path / "nope.tir")


def test_with_values(tire) -> None:
    t2 = tire.with_values(LMUX=0.5)
    assert t2["LMUX"] == 0.5 and tire["LMUX"] == 1.0
    with pytest.raises(KeyError, match="unknown"):
        tire.with_values(NOT_A_KEY=1.0)


_SHAPE = "\n[SHAPE]\n{radial width}\n 1.0    0.0\n 1.0    0.4  $ a comment\n 0.9    1.0\n"


def test_a_shape_table_is_read_beside_the_coefficients(tire_path: Path) -> None:
    # MF-Tyre's files carry a [SHAPE] table ({header}, rows of numbers), which had been
    # refused as "expected 'KEY = value'" (stop 57)
    text = tire_path.read_text()
    plain, shaped = parse_tir(text), parse_tir(text + _SHAPE)
    assert shaped.values == plain.values and plain.tables == {}
    assert shaped.tables == {"SHAPE": ("radial width", ((1.0, 0.0), (1.0, 0.4), (0.9, 1.0)))}


@pytest.mark.parametrize(("tail", "says"), [
    ("\n[SHAPE]\n 1.0 0.0\n", "outside a table"),
    ("\n[SHAPE]\n{radial width\n 1.0 0.0\n", "unterminated table header"),
    ("\n[SHAPE]\n{a}\n 1 0\n{b}\n 1 0\n", "a second table in [SHAPE]"),
    ("\n[SHAPE]\n{a}\n 1 0\nwidth\n", "expected 'KEY = value'"),
])
def test_a_table_that_is_not_one_is_refused_by_its_line(tire_path: Path, tail: str,
                                                        says: str) -> None:
    with pytest.raises(TirError, match=re.escape(says)):
        parse_tir(tire_path.read_text() + tail, "t.tir")
