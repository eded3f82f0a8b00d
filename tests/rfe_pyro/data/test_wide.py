"""Logs with a column per wheel: read a row per wheel in the log's time order, the same table
as the log written a row per tire; what no reading makes safe is refused in one line."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from rfe_pyro.data.logs import iter_log_chunks
from rfe_pyro.data.schema import WHEELS
from rfe_pyro.data.validation import DataError
from rfe_pyro.data.wide import (
    WheelColumns,
    WheelRows,
    guess_wheel_columns,
    melt_wheels,
    wheel_plan,
)

REQUIRE = ("kappa", "alpha", "Fz", "Fx", "Fy")
PER_WHEEL = ("kappa", "alpha", "Fz", "Fx", "Fy", "mu")


def _long(n: int = 30) -> pd.DataFrame:
    """A row per tire and instant, the wheels of an instant in a row, as the simulator."""
    rng = np.random.default_rng(3)
    m = n * len(WHEELS)
    kappa, alpha, fz = rng.normal(0, 0.01, m), rng.normal(0, 0.02, m), rng.uniform(2e3, 6e3, m)
    return pd.DataFrame({"run_id": np.repeat([1, 2], m // 2), "t": np.repeat(np.arange(n) / 100, 4),
                         "wheel": np.tile(WHEELS, n), "kappa": kappa, "alpha": alpha, "Fz": fz,
                         "Fx": 15 * fz * kappa, "Fy": -12 * fz * alpha,
                         "mu": np.tile([0.5, 0.5, 0.8, 0.8], n)})


def _wide(df: pd.DataFrame, layout: WheelColumns | None = None,
          names: dict[str, str] | None = None) -> pd.DataFrame:
    layout, names = layout or WheelColumns(), names or {}
    out = df.iloc[0::4][["run_id", "t"]].reset_index(drop=True)
    for j, w in enumerate(WHEELS):
        part = df.iloc[j::4].reset_index(drop=True)
        for c in PER_WHEEL:
            out[layout.column(names.get(c, c), w)] = part[c]
    return out


@pytest.mark.parametrize("pattern", ["{name}_{wheel}", "{wheel}.{name}", "{name}[{wheel}]"])
def test_a_wide_log_reads_to_the_long_table_in_time_order(pattern: str, tmp_path: Path) -> None:
    long = _long()
    layout = WheelColumns(pattern)
    path = tmp_path / "wide.csv"
    _wide(long, layout).to_csv(path, index=False)
    plain = tmp_path / "long.csv"
    long.to_csv(plain, index=False)
    want = pd.concat([c.rows for c in iter_log_chunks(plain, 1000, REQUIRE)], ignore_index=True)
    for chunk_rows in (1000, 7):  # whole, and file rows split over chunks
        got = pd.concat([c.rows for c in iter_log_chunks(path, chunk_rows, REQUIRE,
                                                         wheel_columns=layout)],
                        ignore_index=True)
        pd.testing.assert_frame_equal(got[want.columns], want)


def test_the_logs_own_names_map_before_the_wheel(tmp_path: Path) -> None:
    # SR_FL is kappa of wheel FL under --columns kappa=SR; a minus sign negates it as ever
    long = _long()
    own = {"kappa": "SR", "alpha": "SA"}
    path = tmp_path / "wide.parquet"
    wide = _wide(long, names=own)
    wide[[f"SA_{w}" for w in WHEELS]] *= -1
    wide.to_parquet(path)
    got = next(iter_log_chunks(path, 1000, REQUIRE, columns={"kappa": "SR", "alpha": "-SA"},
                               wheel_columns=WheelColumns())).rows
    np.testing.assert_array_equal(got["alpha"], long["alpha"])
    np.testing.assert_array_equal(got["kappa"], long["kappa"])
    assert list(got["wheel"][:4]) == list(WHEELS)


def test_a_bad_value_is_named_by_its_file_row_and_wheel(tmp_path: Path) -> None:
    path = tmp_path / "wide.csv"
    wide = _wide(_long())
    wide.loc[11, "Fz_RL"] = np.nan
    wide.to_csv(path, index=False)
    with pytest.raises(DataError, match=r"wide.csv, row 12, wheel RL, column 'Fz': value nan"):
        list(iter_log_chunks(path, 5, REQUIRE, wheel_columns=WheelColumns()))
    # skipped instead: that tire's row only, the instant's other wheels kept
    chunks = list(iter_log_chunks(path, 5, REQUIRE, skip_invalid=True,
                                  wheel_columns=WheelColumns()))
    valid = np.concatenate([c.valid for c in chunks])
    assert np.flatnonzero(~valid).tolist() == [11 * 4 + 2]
    rows = WheelRows(np.array([7, 8]), WHEELS)
    assert rows[5] == "8, wheel FR" and rows[np.array([False] * 5 + [True] * 3)][0] == \
        "8, wheel FR"


def test_a_layout_the_columns_do_not_follow_is_refused(tmp_path: Path) -> None:
    wide = _wide(_long())
    cases = [
        (wide.drop(columns=["Fy_RR"]), WheelColumns(),
         r"'Fy' is logged for wheels FL, FR, RL only \(no 'Fy_RR'\); name the wheels"),
        (wide.assign(mu=0.5), WheelColumns(), r"'mu' is logged both per wheel \('mu_FL'"),
        (wide.assign(wheel="FL"), WheelColumns(), "has a 'wheel' column and columns per wheel"),
        (wide, WheelColumns("{wheel}:{name}"),
         r"no column is named as .* \(its columns look like '\{name\}_\{wheel\}', e.g. 'Fz_FL'\)"),
        (_long(), WheelColumns(), "has a 'wheel' column, a row per tire already"),
    ]
    for df, layout, message in cases:
        with pytest.raises(DataError, match=message):
            wheel_plan(list(df.columns), layout, "log.csv")
    # the same columns under the layout they follow pass, four wheels or two
    plan = wheel_plan(list(wide.columns), WheelColumns(), "log.csv")
    assert plan.names == PER_WHEEL and plan.shared == ("run_id", "t")
    front = wide[["run_id", "t", *(c for c in wide.columns if c.endswith(("_FL", "_FR")))]]
    two = WheelColumns(wheels=("FL", "FR"))
    assert len(melt_wheels(front, wheel_plan(list(front.columns), two, "log.csv"))) == \
        2 * len(front)


def test_a_pattern_or_wheels_that_cannot_be_are_refused() -> None:
    for pattern in ("{name}", "{wheel}_{wheel}", "{name}_{wheel}_{x}", "Fz_FL"):
        with pytest.raises(ValueError, match="must hold {name} and {wheel} once each"):
            WheelColumns(pattern)
    for wheels in ((), ("FL", "FL"), ("FL", "")):
        with pytest.raises(ValueError, match="wheels must be distinct non-empty names"):
            WheelColumns(wheels=wheels)


def test_a_log_read_a_row_per_tire_that_has_a_column_per_wheel_names_its_layout(
        tmp_path: Path) -> None:
    path = tmp_path / "wide.csv"
    _wide(_long()).to_csv(path, index=False)
    with pytest.raises(DataError, match=r"has a column per wheel \(kappa_FL, kappa_FR, kappa_RL, "
                       r"kappa_RR\); read it so with --wheel-columns '\{name\}_\{wheel\}'"):
        list(iter_log_chunks(path, 1000, REQUIRE))
    assert guess_wheel_columns(["FzFL", "FzFR", "FzRL", "FzRR"], ["Fz"]).pattern == \
        "{name}{wheel}"
    assert guess_wheel_columns(["Fz_FL", "Fz_FR"], ["Fz"]) is None  # not every wheel
