"""The data loader: schema, column mapping, and each bad-input error."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from rfe_pyro.data.io import REQUIRED, load_table, parse_column_map
from rfe_pyro.data.validation import DataError


def _table(n: int = 6) -> pd.DataFrame:
    rng = np.random.default_rng(0)
    return pd.DataFrame({"kappa": rng.normal(0, 0.01, n), "alpha": rng.normal(0, 0.02, n),
                         "Fz": rng.uniform(2000, 6000, n), "Fx": rng.normal(0, 500, n),
                         "Fy": rng.normal(0, 500, n), "mu": 0.5})


def test_cli_simulate_writes_schema_and_figures(small_dataset: Path) -> None:
    for name in ("train.parquet", "test.parquet", "meta.json", "coverage.png",
                 "maneuvers.png"):
        assert (small_dataset / name).stat().st_size > 0
    train = load_table(small_dataset / "train.parquet")
    for c in ("run_id", "maneuver", "wheel", "t", "mu", *REQUIRED, "Mz", "vx", "kappa_true",
              "alpha_true", "Fz_true", "Fx_true", "Fy_true", "Mz_true"):
        assert c in train.columns
    meta = json.loads((small_dataset / "meta.json").read_text())
    assert meta["scale"] == "small" and meta["seed"] == 1
    # noise is there and of the documented size
    assert 80 < (train.Fx - train.Fx_true).std() < 120


def test_csv_with_other_names_and_degrees(tmp_path: Path) -> None:
    df = _table().rename(columns={"kappa": "SR", "alpha": "SA"})
    df["SA"] = np.rad2deg(df["SA"]) * 50  # make some angles look like degrees
    src = tmp_path / "m.csv"
    df.to_csv(src, index=False)
    cols = parse_column_map("kappa=SR, alpha=SA")
    with pytest.raises(DataError, match=r"m.csv, row \d+, column 'alpha'.*looks like degrees"):
        load_table(src, columns=cols)
    out = load_table(src, columns=cols, alpha_unit="deg")
    np.testing.assert_allclose(out.alpha, np.deg2rad(df.SA))


@pytest.mark.parametrize(("row", "col", "value", "pattern"), [
    (3, "Fx", np.nan, r"row 4, column 'Fx'.*not a finite"),
    (0, "Fy", np.inf, r"row 1, column 'Fy'.*not a finite"),
    (2, "Fz", 0.0, r"row 3, column 'Fz'.*must be > 0"),
    (5, "mu", -0.1, r"row 6, column 'mu'.*must be > 0"),
    (1, "kappa", 12.0, r"row 2, column 'kappa'.*looks like percent"),
])
def test_bad_values_are_named(tmp_path: Path, row: int, col: str, value: float,
                              pattern: str) -> None:
    df = _table()
    df.loc[row, col] = value
    for suffix in (".csv", ".parquet"):
        src = tmp_path / f"bad{suffix}"
        df.to_parquet(src) if suffix == ".parquet" else df.to_csv(src, index=False)
        with pytest.raises(DataError, match=re.escape(str(src)) + ".*" + pattern):
            load_table(src)


def test_value_faults_are_the_rows_the_checks_refuse() -> None:
    # a clean table has none; each refused value is found in its row and no other, as the
    # fault the refusal names (NaN and inf as not finite, a load of 0 or friction below it)
    from rfe_pyro.data.io import validate_table, value_faults
    from rfe_pyro.data.validation import ValueFault

    df = _table(12)
    assert value_faults(df) == {}
    df.loc[3, "Fx"], df.loc[0, "Fy"], df.loc[[2, 7], "Fz"] = np.nan, np.inf, 0.0
    df.loc[5, "mu"], df.loc[7, "Fy"] = -0.1, np.nan
    got = {k: np.flatnonzero(v).tolist() for k, v in value_faults(df).items()}
    assert got == {"Fx not a finite number": [3], "Fy not a finite number": [0, 7],
                   "Fz <= 0": [2, 7], "mu <= 0": [5]}
    with pytest.raises(ValueFault, match="row 4, column 'Fx'"):  # column by column
        validate_table(df, "log")
    # a part of a file names the file's own rows
    with pytest.raises(ValueFault, match="row 1007, column 'Fx'"):
        validate_table(df, "log", rows=1004 + np.arange(len(df)))


def test_missing_column_and_mapping(tmp_path: Path) -> None:
    src = tmp_path / "m.csv"
    _table().drop(columns="Fy").to_csv(src, index=False)
    with pytest.raises(DataError, match="missing column.*'Fy'"):
        load_table(src)
    with pytest.raises(DataError, match="mapped column.*Fy=LatForce"):
        load_table(src, columns={"Fy": "LatForce"})
    with pytest.raises(DataError, match="must look like name=COLUMN"):
        parse_column_map("kappa")


def test_empty_and_unknown_files(tmp_path: Path) -> None:
    empty = tmp_path / "e.csv"
    empty.write_text("")
    with pytest.raises(DataError, match="empty"):
        load_table(empty)
    header_only = tmp_path / "h.csv"
    header_only.write_text("kappa,alpha,Fz,Fx,Fy\n")
    with pytest.raises(DataError, match="empty"):
        load_table(header_only)
    with pytest.raises(DataError, match="unknown format"):
        (tmp_path / "x.log").write_text("x")
        load_table(tmp_path / "x.log")
    with pytest.raises(DataError, match="no such file"):
        load_table(tmp_path / "absent.csv")


def test_good_table_passes_unchanged(tmp_path: Path) -> None:
    src = tmp_path / "ok.csv"
    df = _table()
    df.to_csv(src, index=False)
    out = load_table(src)
    pd.testing.assert_frame_equal(out, df, check_dtype=False)


def test_unit_checks_pass_real_data_at_every_friction(small_dataset: Path) -> None:
    # the physics check cuts both ways: logs in fractions and radians pass, on every single
    # road (ice included); the same logs in percent or degrees are refused, always on whole
    # splits and on most single roads (a short log on one road may not carry the evidence,
    # and then the check stays silent rather than guess)
    from rfe_pyro.data.validation import DataError, check_units

    def refused(df: pd.DataFrame) -> bool:
        try:
            check_units(df, "x")
        except DataError:
            return True
        return False

    pct = lambda d: d.assign(kappa=d.kappa * 100)  # noqa: E731
    deg = lambda d: d.assign(alpha=np.rad2deg(d.alpha))  # noqa: E731
    roads = []
    for split in ("train", "test"):
        df = pd.read_parquet(small_dataset / f"{split}.parquet")
        assert not refused(df) and refused(pct(df)) and refused(deg(df))
        roads += [g for _, g in df.groupby("mu")]
    assert not any(refused(r) for r in roads)
    assert np.mean([refused(pct(r)) for r in roads]) >= 0.8
    assert np.mean([refused(deg(r)) for r in roads]) >= 0.8


def _refusal(check, df: pd.DataFrame) -> str | None:
    try:
        check(df, "x")
    except DataError as exc:
        return str(exc)
    return None


def test_sign_check_passes_real_data_and_refuses_axes_of_the_other_sign(
        small_dataset: Path) -> None:
    # both ways: simulated logs (ISO-W) pass on whole splits and on every single road; the
    # same logs with the slip angle or the slip ratio defined the other way round are refused
    # on whole splits with the --columns fix, one side of the car mirrored with the wheels
    # named, and single roads are refused where they carry the evidence
    from rfe_pyro.data.validation import check_signs

    def flip(d: pd.DataFrame, col: str) -> pd.DataFrame:
        return d.assign(**{col: -d[col]})

    roads = []
    for split in ("train", "test"):
        df = pd.read_parquet(small_dataset / f"{split}.parquet")
        assert _refusal(check_signs, df) is None
        for slip, force in (("alpha", "Fy"), ("kappa", "Fx")):
            for col in (slip, force):
                said = _refusal(check_signs, flip(df, col))
                assert said is not None and f"--columns {slip}=-{slip}" in said, said
        right = df["wheel"].isin(["FR", "RR"])
        said = _refusal(check_signs, df.assign(Fy=np.where(right, -df["Fy"], df["Fy"])))
        assert said is not None and "mirrors wheel(s) 'FR', 'RR'" in said, said
        numbered = df.assign(wheel=df["wheel"].map({"FL": 0, "FR": 1, "RL": 2, "RR": 3}),
                             Fy=np.where(right, -df["Fy"], df["Fy"]))
        assert "x, wheel 1: " in _refusal(check_signs, numbered)  # as the log names them
        roads += [g for _, g in df.groupby(["run_id", "mu"])]
    assert not any(_refusal(check_signs, r) for r in roads)
    for slip in ("alpha", "kappa"):
        assert np.mean([_refusal(check_signs, flip(r, slip)) is not None for r in roads]) > 0.25


def test_sign_check_says_nothing_without_evidence() -> None:
    from rfe_pyro.data.validation import SIGN_ROWS_MIN, check_signs

    # too few rows beyond the slip where the sign is sure: silent; one more row: refused
    n = SIGN_ROWS_MIN - 1
    df = pd.DataFrame({"kappa": [0.001] * 300 + [0.1] * n, "alpha": 0.0, "Fz": 4000.0,
                       "Fx": [50.0] * 300 + [-2000.0] * n, "Fy": 0.0})
    assert _refusal(check_signs, df) is None
    more = pd.concat([df, df.tail(1)], ignore_index=True)
    assert "'Fx' has the sign of 'kappa' in 0% of the 50 rows" in _refusal(check_signs, more)


def test_a_minus_sign_in_the_column_mapping_negates_the_column(tmp_path: Path) -> None:
    df = _table().rename(columns={"alpha": "SA", "kappa": "-SR"})
    src = tmp_path / "log.csv"
    df.to_csv(src, index=False)
    out = load_table(src, columns={"alpha": "-SA", "Fy": "-Fy", "kappa": "-SR"})
    assert np.array_equal(out["alpha"], -df["SA"]) and np.array_equal(out["Fy"], -df["Fy"])
    # a column whose own name starts with the sign is taken as it is
    assert np.array_equal(out["kappa"], df["-SR"])
    # a value that is not a number is named as the log has it, not negated
    df.astype({"SA": object}).assign(SA=lambda d: d["SA"].where(d.index != 3, "abc")).to_csv(
        src, index=False)
    with pytest.raises(DataError, match=r"row 4, column 'alpha': value 'abc'"):
        load_table(src, columns={"alpha": "-SA", "kappa": "-SR"})
    with pytest.raises(DataError, match="must look like name=COLUMN"):
        parse_column_map("alpha=-")


def test_unit_check_says_nothing_without_evidence() -> None:
    from rfe_pyro.data.validation import check_units

    # too few excited rows to tell: no refusal on a guess
    df = pd.DataFrame({"kappa": [0.0] * 50 + [2.0] * 10, "alpha": 0.0, "Fz": 4000.0,
                       "Fx": 10.0, "Fy": 0.0, "mu": 0.5})
    check_units(df, "quiet")


def test_rows_per_chunk_fits_the_budget_and_gives_at_least_one_row() -> None:
    from rfe_pyro.data.tensors import CHUNK_BYTES, rows_per_chunk

    assert rows_per_chunk(99 * 8) * 99 * 8 * 4 <= CHUNK_BYTES
    assert (rows_per_chunk(99 * 8) + 1) * 99 * 8 * 4 > CHUNK_BYTES
    assert rows_per_chunk(10 * CHUNK_BYTES) == 1


def test_a_missing_column_names_the_file_column_that_looks_like_it() -> None:
    from rfe_pyro.data.validation import require_columns

    df = pd.DataFrame(columns=["fz", "alpha [rad]", "Fx_N", "Fy (N)", "SR", "t_s"])
    with pytest.raises(DataError, match=r"--columns 'kappa=SR,alpha=alpha \[rad\],Fz=fz,"
                                        r"Fx=Fx_N,Fy=Fy \(N\),t=t_s' \(in Python: columns="
                                        r"\{'kappa': 'SR', 'alpha': 'alpha \[rad\]', 'Fz': 'fz', "
                                        r"'Fx': 'Fx_N', 'Fy': 'Fy \(N\)', 't': 't_s'\}\)$"):
        require_columns(df, ["kappa", "alpha", "Fz", "Fx", "Fy", "t"], "log.csv", "--columns")
    # the names rigs and loggers give them, with a slip angle in degrees named so
    rig = pd.DataFrame(columns=["Slip Ratio", "Slip-Angle [deg]", "Normal Load (N)",
                                "Longitudinal_Force_N", "lateral force", "Mz"])
    with pytest.raises(DataError, match=r"--columns 'kappa=Slip Ratio,alpha=Slip-Angle \[deg\],"
                                        r"Fz=Normal Load \(N\),Fx=Longitudinal_Force_N,"
                                        r"Fy=lateral force' --alpha-unit deg \(in Python: "
                                        r"columns=\{.*'Fy': 'lateral force'\}, "
                                        r"alpha_unit='deg'\)$"):
        require_columns(rig, ["kappa", "alpha", "Fz", "Fx", "Fy"], "log.csv", "--columns")
    with pytest.raises(DataError, match=r"--columns kappa=NAME \(in Python: columns="
                                        r"\{'kappa': 'NAME'\}\)$"):  # not a guess too far
        require_columns(pd.DataFrame(columns=["slip", "ratio"]), ["kappa"], "log.csv",
                        "--columns")
    # two look-alikes are no suggestion; without a mapping option, no hint
    with pytest.raises(DataError, match=r"--columns Fz=NAME \(in Python: columns="
                                        r"\{'Fz': 'NAME'\}\)$"):
        require_columns(pd.DataFrame(columns=["fz", "Fz_N"]), ["Fz"], "log.csv", "--columns")
    with pytest.raises(DataError, match=r"the file has 'fz'$"):
        require_columns(pd.DataFrame(columns=["fz"]), ["Fz"], "log.csv")


def test_a_time_column_that_goes_back_is_refused_and_runs_one_after_another_named() -> None:
    from rfe_pyro.data.validation import check_time_order

    t = np.arange(500) / 100.0
    check_time_order(t, "log")
    check_time_order(t, "log", earlier=-0.01)  # on from an earlier chunk
    check_time_order(np.r_[t, t[-1]], "log")  # a repeated instant is not going back
    runs = r"a log of runs one after another, each from its own start, needs a run_id"
    with pytest.raises(DataError, match=rf"^log go back in time \(column 't'\) at 1 place\(s\), "
                                        rf"first from 4.99 to 0; {runs}"):
        check_time_order(np.r_[t, t], "log")  # two runs, no run id
    with pytest.raises(DataError, match=rf"first from 7 to 0; {runs}"):
        check_time_order(t, "log", earlier=7.0)  # across chunks
    # shuffled rows go back at many places: sorted, not told apart
    with pytest.raises(DataError, match="at 2.. place.*; sort the log by t") as exc:
        check_time_order(np.random.default_rng(0).permutation(t), "log")
    assert "run_id" not in str(exc.value)


def test_a_time_column_in_milliseconds_or_microseconds_is_refused_and_converted(
        tmp_path: Path) -> None:
    from rfe_pyro.data.validation import TIME_STEP_MAX, check_time_step

    t = np.arange(200) / 100.0  # 100 Hz in seconds
    for ok in (t, np.arange(200) / 10.0, np.delete(t, np.arange(0, 200, 3)),
               np.arange(11) * TIME_STEP_MAX):  # 10 Hz, dropouts, the largest step
        check_time_step(ok, "log")
    for scale, step, name, unit, hz in [(1e3, "10", "milliseconds", "ms", "100"),
                                        (1e6, "10000", "microseconds", "us", "100"),
                                        (1e2, "1", "milliseconds", "ms", "1e\\+03")]:
        with pytest.raises(DataError, match=rf"^log, column 't': the median step between "
                                            rf"samples is {step}, .* looks like {name} "
                                            rf"\({hz} Hz\): pass --time-unit {unit} "):
            check_time_step(t * scale, "log")
    check_time_step(t[:10] * 1e3, "log")  # 9 steps: too few to judge
    with pytest.raises(DataError, match="milliseconds"):
        check_time_step(t[:11] * 1e3, "log")
    # the unit converts a table's t to seconds; an unknown unit is refused
    src = tmp_path / "log.csv"
    _table().assign(t=np.arange(6) * 10.0).to_csv(src, index=False)
    np.testing.assert_allclose(load_table(src, time_unit="ms")["t"], np.arange(6) / 100.0)
    with pytest.raises(DataError, match="time unit must be one of s, ms, us, got 'min'"):
        load_table(src, time_unit="min")


def test_a_row_without_the_name_of_its_sequence_is_found_both_ways() -> None:
    from rfe_pyro.data.validation import ValueFault, check_named, unnamed_faults

    named = pd.DataFrame({"run_id": [1, 1, 2], "wheel": ["FL", "FR", "FL"]})
    check_named(named, ("run_id", "wheel"), "log.csv")  # every row named: silent
    assert unnamed_faults(named, ("run_id", "wheel")) == {}
    holes = named.astype({"run_id": float, "wheel": object})
    holes.loc[2, "run_id"], holes.loc[1, "wheel"] = np.nan, None
    faults = unnamed_faults(holes, ("run_id", "wheel"))
    assert {k: v.tolist() for k, v in faults.items()} == {
        "run_id missing": [False, False, True], "wheel missing": [False, True, False]}
    with pytest.raises(ValueFault, match=r"log.csv, row 12, column 'run_id': no value; the "
                                         r"filter runs per run_id and wheel.*--fuse none"):
        check_named(holes, ("run_id", "wheel"), "log.csv", np.array([10, 11, 12]))
    # fused per vehicle the wheel names nothing; a log without run_id is one run
    check_named(holes.drop(columns="run_id"), ("run_id",), "log.csv")
    with pytest.raises(ValueFault, match=r"row 2, column 'wheel': .*runs per wheel, .*"
                                         r"--fuse vehicle"):
        check_named(holes.drop(columns="run_id"), ("run_id", "wheel"), "log.csv")


def test_a_log_to_estimate_may_lack_its_reference_friction_on_some_rows() -> None:
    # mu only scores a log's estimates: a row without it is estimated (mu_gaps), while a
    # table to train on, or a value there that is wrong, is refused as ever
    from rfe_pyro.data.io import validate_table, value_faults

    df = _table(12)
    df.loc[[1, 4], "mu"] = np.nan
    with pytest.raises(DataError, match=r"row 2, column 'mu': value nan is not a finite"):
        validate_table(df, "t.csv")
    out = validate_table(df, "t.csv", mu_gaps=True)
    assert out["mu"].isna().sum() == 2 and out["mu"].dtype == np.float64
    assert value_faults(df, mu_gaps=True) == {}
    assert list(value_faults(df)) == ["mu not a finite number"]
    for bad, fault, says in ((np.inf, "mu not a finite number", "is not a finite number"),
                             (-0.2, "mu <= 0", "must be > 0")):
        wrong = df.copy()
        wrong.loc[7, "mu"] = bad
        with pytest.raises(DataError, match=rf"row 8, column 'mu': value {bad!r} {says}; a "
                                            "missing value is a row without one"):
            validate_table(wrong, "t.csv", mu_gaps=True)
        found = value_faults(wrong, mu_gaps=True)
        assert list(found) == [fault] and np.flatnonzero(found[fault]).tolist() == [7]
    text = df.astype({"mu": object})
    text.loc[7, "mu"] = "abc"
    with pytest.raises(DataError, match=r"row 8, column 'mu': value 'abc' is not a finite"):
        validate_table(text, "t.csv", mu_gaps=True)
