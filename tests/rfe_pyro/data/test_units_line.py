"""A line of units under a CSV log's header (``s,-,rad,N``, as loggers write it) is read
past, and what it says is checked against the units the log is read in: agreeing, the log
reads as the same log without the line, whole and in chunks; disagreeing (a time in ms read
as seconds, degrees read as radians), in a unit no quantity is read in (percent, kN, lbf),
or differing between a vehicle's wheels, it is refused in one line naming the fix (until
stop 59 every such log was refused, told to remove the line)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from rfe_pyro.data.csvfiles import sniff_csv
from rfe_pyro.data.io import load_table
from rfe_pyro.data.logs import iter_log_chunks
from rfe_pyro.data.validation import DataError
from rfe_pyro.data.wide import WheelColumns

REQUIRE = ("kappa", "alpha", "Fz", "Fx", "Fy")


def _frame(n: int = 30) -> pd.DataFrame:
    rng = np.random.default_rng(3)
    fz = rng.uniform(2000, 6000, n)
    kappa, alpha = rng.normal(0, 0.01, n), rng.normal(0, 0.02, n)
    return pd.DataFrame({"t": np.arange(n) * 0.01, "kappa": kappa, "alpha": alpha, "Fz": fz,
                         "Fx": 15 * fz * kappa, "Fy": -12 * fz * alpha, "temp": 21.0})


def _write(path: Path, df: pd.DataFrame, units: list[str] | None, sep: str = ",") -> Path:
    lines = df.to_csv(index=False, sep=sep, decimal="," if sep == ";" else ".").splitlines(True)
    head = [lines[0]] + ([sep.join(units) + "\n"] if units is not None else [])
    path.write_text("".join(head + lines[1:]), encoding="utf-8")
    return path


def _both(path: Path, **options) -> tuple[pd.DataFrame, pd.DataFrame]:
    whole = load_table(path, require=REQUIRE, **options)
    chunks = pd.concat([c.rows for c in iter_log_chunks(path, 7, REQUIRE, **options)],
                       ignore_index=True)
    return whole, chunks


READERS = {"whole": lambda p, **o: load_table(p, require=REQUIRE, **o),
           "chunks": lambda p, **o: list(iter_log_chunks(p, 7, REQUIRE, **o))}


@pytest.mark.parametrize("sep", [",", ";"])
@pytest.mark.parametrize("units", [["s", "-", "rad", "N", "N", "N", "degC"],
                                   ["[s]", "[-]", "[rad]", "[N]", "[N]", "[N]", "[°C]"],
                                   ["sec", "1", "(rad)", "N", "N", "n", ""],
                                   ["", "", "rad", "", "", "", ""]])
def test_a_line_of_units_that_agrees_reads_as_the_log_without_it(
        tmp_path: Path, sep: str, units: list[str]) -> None:
    df = _frame()
    plain = _write(tmp_path / "plain.csv", df, None, sep)
    path = _write(tmp_path / "log.csv", df, units, sep)
    assert sniff_csv(path).units == tuple(zip(df.columns, units, strict=True))
    for got, want in zip(_both(path), _both(plain), strict=True):
        pd.testing.assert_frame_equal(got, want)


def test_the_units_it_gives_are_read_so_with_the_options_that_name_them(
        tmp_path: Path) -> None:
    df = _frame()
    df["t"] *= 1000
    df["alpha"] = np.rad2deg(df["alpha"])
    plain = _write(tmp_path / "plain.csv", df, None)
    path = _write(tmp_path / "log.csv", df, ["ms", "-", "deg", "N", "N", "N", "degC"])
    options = dict(time_unit="ms", alpha_unit="deg")
    for got, want in zip(_both(path, **options), _both(plain, **options), strict=True):
        pd.testing.assert_frame_equal(got, want)
    _write(path, df, ["[ms]", "-", "°", "N", "N", "N", "degC"])
    pd.testing.assert_frame_equal(load_table(path, require=REQUIRE, **options),
                                  load_table(plain, require=REQUIRE, **options))


@pytest.mark.parametrize("read", READERS.values(), ids=READERS.keys())
@pytest.mark.parametrize("units, options, message", [
    (["ms", "-", "rad", "N", "N", "N", ""], {},
     r"column 't' in 'ms'; read it so: --time-unit ms \(time_unit='ms' in Python\)$"),
    (["s", "-", "rad", "N", "N", "N", ""], {"time_unit": "ms"},
     r"column 't' in 's'; read it so: --time-unit s "),
    (["us", "-", "rad", "N", "N", "N", ""], {"time_unit": "ms"},
     r"column 't' in 'us'; read it so: --time-unit us "),
    (["s", "-", "deg", "N", "N", "N", ""], {},
     r"column 'alpha' in 'deg'; read it so: --alpha-unit deg \(alpha_unit='deg' in Python\)$"),
    (["s", "-", "rad", "N", "N", "N", ""], {"alpha_unit": "deg"},
     r"column 'alpha' in 'rad'; read it so: --alpha-unit rad "),
    (["s", "%", "rad", "N", "N", "N", ""], {},
     r"column 'kappa' in '%'; kappa is read as a fraction: divide the column by 100"),
    (["s", "-", "rad", "kN", "N", "N", ""], {},
     r"column 'Fz' in 'kN'; forces are read in N and moments in N·m: multiply the column "
     r"by 1000"),
    (["s", "-", "rad", "N", "lbf", "N", ""], {},
     r"column 'Fx' in 'lbf', not a unit Fx is read in \(N\); fix that field"),
    (["s", "rad", "rad", "N", "N", "N", ""], {},
     r"column 'kappa' in 'rad', not a unit kappa is read in \(none: -\); fix that field"),
    (["h", "-", "rad", "N", "N", "N", ""], {},
     r"column 't' in 'h', not a unit t is read in \(s, ms, us\)"),
])
def test_a_line_of_units_that_disagrees_is_refused_in_one_line(
        tmp_path: Path, read, units: list[str], options: dict, message: str) -> None:
    df = _frame()
    path = _write(tmp_path / "log.csv", df, units)
    with pytest.raises(DataError, match=r"^\S*log.csv: its line of units gives " + message) \
            as caught:
        read(path, **options)
    assert "\n" not in str(caught.value)


def test_the_units_of_a_mapped_column_are_its_files_column(tmp_path: Path) -> None:
    df = _frame().rename(columns={"alpha": "SA", "t": "Time"})
    df["SA"] = -df["SA"]
    path = _write(tmp_path / "log.csv", df, ["ms", "-", "rad", "N", "N", "N", ""])
    columns = {"alpha": "-SA", "t": "Time"}
    with pytest.raises(DataError, match=r"column 'Time' in 'ms'; read it so: --time-unit ms"):
        load_table(path, columns=columns, require=REQUIRE)
    _write(path, df, ["s", "-", "deg", "N", "N", "N", ""])
    with pytest.raises(DataError, match=r"column 'SA' in 'deg'; read it so: --alpha-unit deg"):
        list(iter_log_chunks(path, 7, REQUIRE, columns=columns))
    _write(path, df, ["s", "-", "rad", "N", "N", "N", ""])
    got = load_table(path, columns=columns, require=REQUIRE)
    np.testing.assert_array_equal(got["alpha"], _frame()["alpha"])


def test_a_line_with_a_field_fewer_than_the_header_is_refused(tmp_path: Path) -> None:
    df = _frame()
    text = df.to_csv(index=False).splitlines(True)
    rows = "".join(line.rsplit(",", 1)[0] + "\n" for line in text[1:])  # 6 fields of 7
    path = tmp_path / "log.csv"
    path.write_text(text[0] + "s,-,rad,N,N,N\n" + rows)
    with pytest.raises(DataError, match=r"log.csv, line 2: a line of units under the header "
                                        r"with 6 fields, the header has 7; give each column"):
        sniff_csv(path)


def _wide(n: int = 12) -> pd.DataFrame:
    df = _frame(n)
    out = pd.DataFrame({"t": df["t"]})
    for wheel in ("FL", "FR", "RL", "RR"):
        for name in REQUIRE:
            out[f"{name}_{wheel}"] = df[name]
    return out


def test_a_vehicle_logs_units_are_read_per_quantity_over_its_wheels(tmp_path: Path) -> None:
    df = _wide()
    units = ["ms"] + ["-", "deg", "N", "N", "N"] * 4
    path = _write(tmp_path / "car.csv", df, units)
    plain = _write(tmp_path / "plain.csv", df, None)
    options = dict(wheel_columns=WheelColumns(), time_unit="ms", alpha_unit="deg")
    got = pd.concat([c.rows for c in iter_log_chunks(path, 8, REQUIRE, **options)])
    want = pd.concat([c.rows for c in iter_log_chunks(plain, 8, REQUIRE, **options)])
    pd.testing.assert_frame_equal(got, want)
    with pytest.raises(DataError, match=r"--alpha-unit deg "):
        list(iter_log_chunks(path, 8, REQUIRE, wheel_columns=WheelColumns(), time_unit="ms"))
    units[1 + 5 * 2 + 1] = "rad"  # wheel RL's slip angle
    _write(path, df, units)
    with pytest.raises(DataError, match=r"car.csv: its line of units gives 'alpha' in units "
                                        r"that differ between the wheels \(alpha_FL in 'deg', "
                                        r"alpha_FR in 'deg', alpha_RL in 'rad', alpha_RR in "
                                        r"'deg'\); log one unit for all wheels"):
        list(iter_log_chunks(path, 8, REQUIRE, **options))


def test_a_row_with_a_stray_text_among_numbers_stays_data(tmp_path: Path) -> None:
    df = _frame()
    lines = df.to_csv(index=False).splitlines(True)
    fields = lines[1].split(",")
    fields[2] = "x"  # row 1's slip angle damaged: not a line of units
    path = tmp_path / "log.csv"
    path.write_text(lines[0] + ",".join(fields) + "".join(lines[2:]))
    assert sniff_csv(path).units == ()
    with pytest.raises(DataError, match=r"row 1, column 'alpha'"):
        load_table(path, require=REQUIRE)


@pytest.mark.parametrize("read", READERS.values(), ids=READERS.keys())
@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_a_mapped_column_that_names_its_unit_is_judged_alike(tmp_path: Path, read,
                                                             suffix: str) -> None:
    df = _frame()
    df["alpha"] = np.rad2deg(df["alpha"])
    names = {"alpha": "Slip Angle [deg]", "Fz": "Fz (N)", "Fx": "Fx (wheel 1)", "t": "t [s]"}
    path = tmp_path / f"log{suffix}"
    own = df.rename(columns=names)
    own.to_csv(path, index=False) if suffix == ".csv" else own.to_parquet(path)
    with pytest.raises(DataError, match=r"log.\w+: its column 'Slip Angle \[deg\]' names its "
                                        r"unit 'deg'; read it so: --alpha-unit deg "):
        read(path, columns=names)
    read(path, columns=names, alpha_unit="deg")  # 'wheel 1' is no unit of Fx: not judged
    with pytest.raises(DataError, match=r"its column 't \[s\]' names its unit 's'; read it so: "
                                        r"--time-unit s "):
        read(path, columns=names, alpha_unit="deg", time_unit="ms")
    kn = {**names, "Fz": "Fz (kN)"}
    own.rename(columns={"Fz (N)": "Fz (kN)"}).to_csv(path, index=False) if suffix == ".csv" \
        else own.rename(columns={"Fz (N)": "Fz (kN)"}).to_parquet(path)
    with pytest.raises(DataError, match=r"its column 'Fz \(kN\)' names its unit 'kN'; forces "
                                        r"are read in N and moments in N·m: multiply the "
                                        r"column by 1000"):
        read(path, columns=kn, alpha_unit="deg")


def test_a_log_read_with_its_names_mapped_gives_the_plain_logs_rows(tmp_path: Path) -> None:
    df = _frame()
    plain = _write(tmp_path / "plain.csv", df, None)
    named = {c: f"{c} [{u}]" for c, u in zip(df.columns, ["s", "-", "rad", "N", "N", "N", "C"],
                                            strict=True)}
    path = tmp_path / "named.csv"
    df.rename(columns=named).to_csv(path, index=False)
    columns = {c: named[c] for c in ("t", *REQUIRE)}
    got = _both(path, columns=columns)
    for g, w in zip(got, _both(plain), strict=True):
        pd.testing.assert_frame_equal(g.drop(columns="temp [C]"), w.drop(columns="temp"))


@pytest.mark.parametrize("pad", ["names", "lines"])
def test_names_padded_with_spaces_are_read_without_them(tmp_path: Path, pad: str) -> None:
    df = _frame()
    text = df.to_csv(index=False)
    plain = tmp_path / "plain.csv"
    plain.write_text(text)
    path = tmp_path / "padded.csv"
    if pad == "names":  # a fixed-width export's header
        lines = text.splitlines(True)
        lines[0] = ",".join(f"{c:>8s}" if i % 2 else f"{c:<8s}"
                            for i, c in enumerate(df.columns)) + "\n"
        path.write_text("".join(lines))
    else:  # every line ends in spaces
        path.write_text("".join(line.rstrip("\n") + "   \n" for line in text.splitlines(True)))
    for got, want in zip(_both(path), _both(plain), strict=True):
        pd.testing.assert_frame_equal(got, want)
    path.write_text("kappa ,kappa," + text.split(",", 2)[2])  # one name twice, once padded
    with pytest.raises(DataError, match=r"line 1: duplicate column name\(s\) 'kappa'"):
        load_table(path, require=REQUIRE)


def test_a_line_of_units_before_a_blank_line_is_read_past(tmp_path: Path) -> None:
    df = _frame()
    plain = _write(tmp_path / "plain.csv", df, None)
    head, body = plain.read_text().split("\n", 1)
    path = tmp_path / "log.csv"
    path.write_text(head + "\ns,-,rad,N,N,N,degC\n\n" + body)
    assert dict(sniff_csv(path).units)["alpha"] == "rad"
    for got, want in zip(_both(path), _both(plain), strict=True):
        pd.testing.assert_frame_equal(got, want)


def test_an_aligning_moments_unit_is_judged_where_the_model_reads_it(tmp_path: Path) -> None:
    df = _frame().assign(Mz=lambda d: -0.02 * d["Fy"])
    path = _write(tmp_path / "log.csv", df, ["s", "-", "rad", "N", "N", "N", "", "kNm"])
    load_table(path, require=REQUIRE)  # a run of Fx, Fy: its Mz's unit is not its concern
    list(iter_log_chunks(path, 7, REQUIRE))
    with_mz = (*REQUIRE, "Mz")
    for read in (lambda: load_table(path, require=with_mz),
                 lambda: list(iter_log_chunks(path, 7, with_mz))):
        with pytest.raises(DataError, match=r"column 'Mz' in 'kNm'; forces are read in N and "
                                            r"moments in N·m: multiply the column by 1000"):
            read()
    for unit in ("Nm", "N·m", "[N*m]"):
        _write(path, df, ["s", "-", "rad", "N", "N", "N", "", unit])
        load_table(path, require=with_mz)
    _write(path, df, ["s", "-", "rad", "N", "N", "N", "", "ft-lb"])
    with pytest.raises(DataError, match=r"column 'Mz' in 'ft-lb', not a unit Mz is read in "
                                        r"\(N·m\)"):
        load_table(path, require=with_mz)
    _write(path, df, ["ms", "-", "rad", "N", "N", "N", "", "Nm"])  # t: judged for any run
    with pytest.raises(DataError, match=r"--time-unit ms"):
        load_table(path, require=("kappa",))
