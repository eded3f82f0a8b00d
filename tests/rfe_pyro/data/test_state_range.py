"""The training states' box: which rows lie beyond it, and what a log's loads suggest."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from rfe_pyro.data.state_range import BEYOND, LOAD_UNITS, StateRange, load_unit_hint


def _rows(n: int = 500, seed: int = 0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    return pd.DataFrame({"kappa": rng.normal(0, 0.05, n), "alpha": rng.normal(0, 0.08, n),
                         "Fz": rng.uniform(2000, 6500, n)})


def test_the_rows_a_range_was_taken_from_lie_within_it_and_each_way_beyond_is_named() -> None:
    df = _rows()
    r = StateRange.of_frame(df)
    within = r.beyond(df["kappa"], df["alpha"], df["Fz"])
    assert list(within) == list(BEYOND) and not any(m.any() for m in within.values())
    # one row past each bound, on either sign of each slip: flagged that way and no other
    k, a, f = r.kappa_max, r.alpha_max, r.fz_median
    rows = {"|kappa|": (-1.01 * k, 0.0, f), "|alpha|": (0.0, 1.01 * a, f),
            "Fz below": (0.0, 0.0, 0.99 * r.fz_min), "Fz above": (0.0, 0.0, 1.01 * r.fz_max)}
    for way, (kk, aa, ff) in rows.items():
        got = r.beyond(np.array([kk]), np.array([aa]), np.array([ff]))
        assert [w for w, m in got.items() if m[0]] == [way]


def test_a_range_round_trips_and_refuses_what_no_table_has() -> None:
    r = StateRange.of_frame(_rows())
    assert StateRange.from_dict(r.to_dict()) == r
    assert r.rows == 500 and r.fz_min <= r.fz_median <= r.fz_max
    assert "rad" in r.describe() and "N" in r.describe()
    for bad in ({"kappa_max": -0.1}, {"fz_min": 0.0}, {"fz_median": r.fz_max + 1},
                {"alpha_max": float("nan")}, {"rows": 0}):
        with pytest.raises(ValueError):
            StateRange(**{**r.to_dict(), **bad})


@pytest.mark.parametrize("unit", list(LOAD_UNITS))
def test_loads_in_another_unit_are_named_and_loads_in_range_are_not(unit: str) -> None:
    r = StateRange.of_frame(_rows())
    factor = LOAD_UNITS[unit]
    hint = load_unit_hint(r.fz_median / factor, r)
    assert hint is not None and f"in {unit}" in hint and f"{factor:g}" in hint
    assert load_unit_hint(r.fz_median, r) is None
    assert load_unit_hint(r.fz_min, r) is None and load_unit_hint(r.fz_max, r) is None
    # beyond the range by a factor that is no unit's: said, with no unit named
    for other in (r.fz_median / 2.2, r.fz_median * 1.6):
        hint = load_unit_hint(other, r)
        assert hint is not None and not any(f"in {u}" in hint for u in LOAD_UNITS), hint
    assert "above" in load_unit_hint(r.fz_median * 1.6, r)
