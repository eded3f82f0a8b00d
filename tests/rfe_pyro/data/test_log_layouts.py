"""Logs laid out as pandas and loggers write them read as the schema's table: a named index
holding ``t`` or the sequence keys, a time of datetimes, durations or ISO 8601 text, and the
optional columns under a logger's names (found at stop 58: the index was dropped without a
word, datetimes were read as nanoseconds with a unit advised that was wrong, and a log with
``Time`` and ``Wheel`` columns was fused as one sequence at the nominal rate)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from rfe_pyro.data.io import load_table
from rfe_pyro.data.logs import iter_log_chunks
from rfe_pyro.data.validation import (
    DataError,
    ValueFault,
    require_columns,
    unmapped_look_alikes,
)

REQUIRE = ("kappa", "alpha", "Fz", "Fx", "Fy")


def _log(n: int = 40) -> pd.DataFrame:
    rng = np.random.default_rng(3)
    kappa, alpha = rng.normal(0, 0.01, n), rng.normal(0, 0.02, n)
    fz = rng.uniform(2000, 6000, n)
    return pd.DataFrame({"run_id": 1, "wheel": np.tile(["FL", "FR"], n // 2),
                         "t": np.repeat(np.arange(n // 2) * 0.01, 2), "kappa": kappa,
                         "alpha": alpha, "Fz": fz, "Fx": 15 * fz * kappa,
                         "Fy": -12 * fz * alpha, "mu": 0.5})


def _read_both(path: Path, **kw) -> tuple[pd.DataFrame, pd.DataFrame]:
    whole = load_table(path, require=REQUIRE, **kw)
    chunks = pd.concat([c.rows for c in iter_log_chunks(path, 7, REQUIRE, **kw)],
                       ignore_index=True)
    return whole, chunks


@pytest.mark.parametrize("index", [["t"], ["run_id", "wheel"], ["run_id", "wheel", "t"]])
def test_a_named_index_reads_as_its_columns(tmp_path: Path, index: list[str]) -> None:
    df = _log()
    flat, want = tmp_path / "flat.parquet", tmp_path / "indexed.parquet"
    df.to_parquet(flat)
    df.set_index(index).to_parquet(want)
    for got, plain in zip(_read_both(want), _read_both(flat), strict=True):
        pd.testing.assert_frame_equal(got[plain.columns], plain)
    # an unnamed index stays out (pandas' own RangeIndex, or one written on purpose)
    df.set_index(pd.Index(np.arange(len(df)) * 7)).to_parquet(want)
    assert list(load_table(want, require=REQUIRE).columns) == list(df.columns)


@pytest.mark.parametrize("kind", ["datetime", "datetime_utc", "datetime_us", "timedelta",
                                  "iso_text"])
def test_times_as_dates_or_durations_are_seconds(tmp_path: Path, kind: str) -> None:
    df = _log()
    start = pd.Timestamp("2026-05-01 12:00:00")
    stamps = start + pd.to_timedelta(df["t"], unit="s")
    given = {"datetime": stamps, "datetime_utc": stamps.dt.tz_localize("Europe/Berlin"),
             "datetime_us": stamps.astype("datetime64[us]"),
             "timedelta": pd.to_timedelta(df["t"], unit="s"),
             "iso_text": stamps.dt.strftime("%Y-%m-%dT%H:%M:%S.%f")}[kind]
    path = tmp_path / ("log.csv" if kind == "iso_text" else "log.parquet")
    if kind == "iso_text":
        df.assign(t=given).to_csv(path, index=False)
    else:
        df.assign(t=given).to_parquet(path)
    offset = {"datetime_utc": (start.tz_localize("Europe/Berlin").tz_convert("UTC")
                               .tz_localize(None) - pd.Timestamp(0)).total_seconds(),
              "timedelta": 0.0}.get(kind, (start - pd.Timestamp(0)).total_seconds())
    for got in _read_both(path):
        assert got["t"].dtype == np.float64
        np.testing.assert_allclose(got["t"] - offset, df["t"], atol=1e-6)
    # such a t carries its unit: another is refused, not applied on top
    with pytest.raises(DataError, match=r"column 't': holds datetimes or durations, which "
                                        r"carry their own unit; drop time_unit='ms'"):
        load_table(path, require=REQUIRE, time_unit="ms")


def test_a_time_that_is_no_date_among_dates_is_named_or_skipped(tmp_path: Path) -> None:
    df = _log()
    text = (pd.Timestamp("2026-05-01") + pd.to_timedelta(df["t"], unit="s")).astype(str)
    text.iloc[5] = "sensor lost"
    path = tmp_path / "log.csv"
    df.assign(t=text).to_csv(path, index=False)
    with pytest.raises(ValueFault, match=r"row 6, column 't': value 'sensor lost' is not a "
                                         r"date and time as the column's first \('2026-05-01"):
        load_table(path, require=REQUIRE)
    chunks = list(iter_log_chunks(path, 100, REQUIRE, skip_invalid=True))
    (chunk,) = chunks
    assert not chunk.valid[5] and chunk.valid.sum() == len(df) - 1


def test_the_optional_columns_under_a_loggers_names_are_found() -> None:
    have = ["Time_s", "Wheel", "RunID", "Friction", "kappa", "alpha", "Fz", "Fx", "Fy"]
    assert unmapped_look_alikes(have) == {"run_id": "RunID", "wheel": "Wheel", "t": "Time_s",
                                          "mu": "Friction"}
    assert unmapped_look_alikes(["t", "wheel", "run_id", "mu", "Time"]) == {}  # all there
    assert unmapped_look_alikes(["Tire", "Test", "speed"]) == {}  # no look-alike: no guess
    # a missing required column's fix maps them too, with the unit its name says
    with pytest.raises(DataError, match=r"--columns Fx=Fx_N,wheel=Wheel,t=time_ms --time-unit "
                                        r"ms \(in Python: columns=\{'Fx': 'Fx_N', 'wheel': "
                                        r"'Wheel', 't': 'time_ms'\}, time_unit='ms'\)$"):
        require_columns(pd.DataFrame(columns=["kappa", "alpha", "Fz", "Fx_N", "Fy", "Wheel",
                                              "time_ms"]), REQUIRE, "log.csv", "--columns",
                        optional=("run_id", "wheel", "t", "mu"))


