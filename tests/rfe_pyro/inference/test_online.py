"""OnlineEstimator: samples as they come give what rfe estimate writes for the whole log."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from rfe_pyro.data.validation import TIME_STEPS_MIN, DataError
from rfe_pyro.inference.estimate import EstimateConfig, estimate_log
from rfe_pyro.inference.online import OnlineEstimator
from rfe_pyro.inference.workflow import load_run, run_state_range, run_training_rows

PER_SAMPLE = ("mu_mean", "mu_sd", "mu_q05", "mu_q50", "mu_q95", "excitation", "force_z")
FUSED = ("mu_fused_mean", "mu_fused_sd", "mu_fused_q05", "mu_fused_q50", "mu_fused_q95")


@pytest.fixture(scope="module")
def stream(small_dataset: Path) -> pd.DataFrame:
    """One test run's first 120 instants, its four wheels a row each, in time order."""
    df = pd.read_parquet(small_dataset / "test.parquet")
    one = df[df["run_id"] == df["run_id"].iloc[0]]
    one = one.sort_values(["t", "wheel"], kind="stable").reset_index(drop=True)
    return one[one["t"].isin(np.sort(one["t"].unique())[:120])].reset_index(drop=True)


def _whole_log(small_run: Path, df: pd.DataFrame, tmp_path: Path,
               config: EstimateConfig = EstimateConfig()) -> pd.DataFrame:
    run = load_run(small_run)
    src, out = tmp_path / "log.parquet", tmp_path / "est.parquet"
    df.to_parquet(src)
    estimate_log(run.model, run.guide, src, out, tuple(run.config["model"]["observe"]),
                 config, states=run_state_range(run))
    return pd.read_parquet(out)


def _streamed(est: OnlineEstimator, df: pd.DataFrame, instants: int = 1) -> pd.DataFrame:
    times = df["t"].unique()
    parts = [est.update(df[df["t"].isin(times[i:i + instants])])
             for i in range(0, len(times), instants)]
    return pd.concat(parts, ignore_index=True)


def _assert_same(got: pd.DataFrame, want: pd.DataFrame, rows=slice(None)) -> None:
    assert list(got.columns) == list(want.columns)
    for c in PER_SAMPLE:  # one row's networks against 1,024 rows': the last bits may differ
        np.testing.assert_allclose(got[c].to_numpy()[rows], want[c].to_numpy()[rows],
                                   rtol=1e-5, atol=1e-6, err_msg=c)
    for c in FUSED:
        np.testing.assert_allclose(got[c].to_numpy()[rows], want[c].to_numpy()[rows],
                                   atol=1e-8, err_msg=c)
    assert np.array_equal(got["beyond_training"].to_numpy()[rows],
                          want["beyond_training"].to_numpy()[rows])


@pytest.mark.parametrize("fuse", ["wheel", "vehicle"])
def test_a_stream_an_instant_at_a_time_is_the_whole_log(small_run: Path, stream, tmp_path,
                                                        fuse: str) -> None:
    config = EstimateConfig(fuse=fuse)
    want = _whole_log(small_run, stream, tmp_path, config)
    est = OnlineEstimator.from_run(small_run, config)
    got = _streamed(est, stream)
    _assert_same(got, want)
    # the running summary counts what the whole log's does (a static load is not counted)
    s, w = est.summary.to_dict(), _whole_summary(small_run, stream, tmp_path, config)
    for k in ("rows", "rows_below_zero", "rows_misfit", "rows_beyond_training"):
        assert s[k] == w[k], k
    for k in ("mae", "coverage_90", "fused_mae", "fused_coverage_90"):
        assert s[k] == pytest.approx(w[k], abs=1e-9), k
    # blocks of instants give the same
    _assert_same(_streamed(OnlineEstimator.from_run(small_run, config), stream, 7), want)


def test_wheels_sampled_in_turn_streamed_a_row_at_a_time_are_the_whole_log(
        small_run: Path, stream, tmp_path) -> None:
    # a vehicle's wheels a quarter step apart, fused per vehicle: each wheel's own step
    # weighs the samples (the pending rows keep their wheels until the step is fixed), so the
    # stream is the whole log, and both weigh as the wheels sampled together
    config = EstimateConfig(fuse="vehicle")
    turn = stream.assign(t=stream["t"] + 0.0025 * pd.factorize(stream["wheel"])[0])
    want = _whole_log(small_run, turn, tmp_path, config)
    _assert_same(_streamed(OnlineEstimator.from_run(small_run, config), turn), want)
    together = _whole_log(small_run, stream, tmp_path, config)
    ratio = want["mu_fused_sd"].to_numpy()[40:] / together["mu_fused_sd"].to_numpy()[40:]
    assert np.median(ratio) == pytest.approx(1.0, abs=0.02), np.median(ratio)


def _whole_summary(small_run: Path, df: pd.DataFrame, tmp_path: Path,
                   config: EstimateConfig) -> dict:
    run = load_run(small_run)
    src = tmp_path / "log2.parquet"
    df.to_parquet(src)
    return estimate_log(run.model, run.guide, src, tmp_path / "est2.parquet",
                        tuple(run.config["model"]["observe"]), config,
                        states=run_state_range(run)).to_dict()


def test_at_another_rate_only_each_sequences_first_answer_differs(small_run: Path, stream,
                                                                  tmp_path) -> None:
    # at 1 kHz the first sample of a wheel is answered before its step is known (weighted
    # as at 100 Hz); from the second on the filter is rerun from the first with the step
    fast = stream.assign(t=stream["t"] / 10)
    want = _whole_log(small_run, fast, tmp_path)
    got = _streamed(OnlineEstimator.from_run(small_run), fast)
    first = np.zeros(len(fast), dtype=bool)
    first[fast.groupby("wheel", sort=False).head(1).index] = True
    _assert_same(got, want, ~first)
    gap = np.abs(got["mu_fused_sd"].to_numpy() - want["mu_fused_sd"].to_numpy())
    assert gap[first].min() > 1e-4  # the check can fail: the first answers do differ


def test_a_refused_update_leaves_every_filter_as_it_was(small_run: Path, stream) -> None:
    times = stream["t"].unique()
    est, clean = OnlineEstimator.from_run(small_run), OnlineEstimator.from_run(small_run)
    for t in times[:30]:
        est.update(stream[stream["t"] == t])
        clean.update(stream[stream["t"] == t])
    back = stream[stream["t"] == times[30]].copy()  # the last wheel's clock went back: the
    back.loc[back.index[-1], "t"] = times[5]  # others' filters had moved on before it
    with pytest.raises(DataError, match=r"update 31 \(rows 121-124 so far\): the log's rows "
                                        r"of run_id \d+, wheel RR go back in time"):
        est.update(back)
    nan = stream[stream["t"] == times[30]].copy()
    nan.loc[nan.index[2], "Fy"] = np.nan
    with pytest.raises(DataError,
                       match=r"update 32 \(rows 121-124 so far\), row 3, column 'Fy'"):
        est.update(nan)
    rest = stream[stream["t"].isin(times[30:])]
    _assert_same(_streamed(est, rest), _streamed(clean, rest))
    assert est.summary.rows == clean.summary.rows == len(stream)


def test_a_stream_in_milliseconds_is_refused_once_it_shows_its_steps(small_run: Path,
                                                                     stream) -> None:
    ms = stream.assign(t=stream["t"] * 1000)
    times = ms["t"].unique()
    est = OnlineEstimator.from_run(small_run)
    for t in times[:TIME_STEPS_MIN]:  # fewer steps than the check judges: answered
        est.update(ms[ms["t"] == t])
    with pytest.raises(DataError, match="looks like milliseconds"):
        est.update(ms[ms["t"] == times[TIME_STEPS_MIN]])
    # read in its unit it is the seconds stream
    got = _streamed(OnlineEstimator.from_run(small_run, EstimateConfig(time_unit="ms")), ms)
    _assert_same(got, _streamed(OnlineEstimator.from_run(small_run), stream))


def test_one_row_as_a_mapping_and_what_does_not_apply(small_run: Path, stream) -> None:
    from rfe_pyro.data.wide import WheelColumns

    est = OnlineEstimator.from_run(small_run, EstimateConfig(fuse="none"))
    row = {c: stream[c].iloc[0] for c in ("t", "wheel", "kappa", "alpha", "Fz", "Fx", "Fy")}
    out = est.update(row)
    assert len(out) == 1 and "mu_fused_mean" not in out and out["mu_sd"].iloc[0] > 0
    # a missing column's fix in the form a library caller gives it, beside the CLI's
    with pytest.raises(DataError, match=r"missing column\(s\) 'Fx'.*--columns Fx=Fx_N "
                                        r"\(in Python: columns=\{'Fx': 'Fx_N'\}\)$"):
        est.update({("Fx_N" if k == "Fx" else k): v for k, v in row.items()})
    with pytest.raises(ValueError, match="wheel_columns does not apply"):
        OnlineEstimator.from_run(small_run, EstimateConfig(
            wheel_columns=WheelColumns("{name}_{wheel}", ("FL", "FR"))))
    assert est.warnings() == []
    with pytest.raises(DataError, match=r"update 3: the columns hold different numbers of "
                                        r"values \(t 2, wheel 3\); .*a single value for "):
        est.update({**row, "t": [1.0, 1.01], "wheel": ["FL", "FR", "RL"]})
    # an instant's wheels as arrays, its time and run once: the values hold for every row
    times = stream["t"].unique()
    instant = stream[stream["t"] == times[1]]
    given = {c: instant[c].to_numpy() for c in ("wheel", "kappa", "alpha", "Fz", "Fx", "Fy")}
    by_map = OnlineEstimator.from_run(small_run).update(
        {**given, "t": float(times[1]), "run_id": int(instant["run_id"].iloc[0])})
    by_frame = OnlineEstimator.from_run(small_run).update(instant)
    for c in ("run_id", "t", "wheel", *PER_SAMPLE, *FUSED):
        assert np.array_equal(by_map[c].to_numpy(), by_frame[c].to_numpy()), c
    # built from parts without states: its note says so, not that a run lacks them
    run = load_run(small_run)
    parts = OnlineEstimator(run.model, run.guide, tuple(run.config["model"]["observe"]))
    parts.update(row)
    (note,) = parts.warnings()
    assert note.kind == "no_states" and "was given no training states" in note.text


def test_rows_as_records_a_structured_array_or_a_series_are_the_frames_rows(
        small_run: Path, stream) -> None:
    # a logger's records (a list of row dicts) and a numpy structured array had ended in an
    # AttributeError; anything else is refused naming what is taken (stop 57)
    times = stream["t"].unique()
    first = stream[stream["t"] == times[0]]
    want = OnlineEstimator.from_run(small_run).update(first)
    for given in (first.to_dict("records"), first.to_records(index=False)):
        got = OnlineEstimator.from_run(small_run).update(given)
        for c in ("wheel", *PER_SAMPLE, *FUSED):
            assert np.array_equal(got[c].to_numpy(), want[c].to_numpy()), c
    one = OnlineEstimator.from_run(small_run).update(first.iloc[0])  # a Series: one row
    assert len(one) == 1 and one["mu_mean"].iloc[0] == pytest.approx(want["mu_mean"].iloc[0])
    est = OnlineEstimator.from_run(small_run)
    with pytest.raises(DataError, match="rows of type str are not taken"):
        est.update("FL,0.01,0.02")
    with pytest.raises(DataError, match=r"update 2 \(no rows; 0 so far\): the table is empty"):
        est.update(first.iloc[:0])
    with pytest.raises(DataError, match=r"update 3 \(no rows; 0 so far\): the table is empty"):
        est.update({})  # no rows and no columns: empty, not missing every column


def test_a_dropout_is_answered_unestimated_with_skip_and_the_stream_goes_on(
        small_run: Path, stream, tmp_path) -> None:
    # past each wheel's first 10 steps (before them an answer uses the step seen so far,
    # which a dropout's gap moves)
    holes = stream.copy()
    holes.loc[[90, 200], "Fx"] = np.nan
    holes.loc[[141], "Fz"] = 0.0
    config = EstimateConfig(invalid_rows="skip")
    want = _whole_log(small_run, holes, tmp_path, config)
    est = OnlineEstimator.from_run(small_run, config)
    got = _streamed(est, holes)
    bad = np.isin(np.arange(len(holes)), [90, 141, 200])
    assert np.array_equal(got["valid"].to_numpy(), ~bad)
    assert got.loc[bad, ["mu_mean", "mu_fused_mean"]].isna().all().all()
    _assert_same(got[~bad].reset_index(drop=True), want[~bad].reset_index(drop=True))
    assert est.summary.to_dict()["invalid"] == {"Fx not a finite number": 2, "Fz <= 0": 1}
    # without skip the dropout is refused, naming the call, its row and column
    with pytest.raises(DataError,
                       match=r"update 23 \(rows 89-92 so far\), row 3, column 'Fx'"):
        _streamed(OnlineEstimator.from_run(small_run), holes)


def test_a_row_without_its_wheel_is_refused_or_skipped_never_answered_at_random(
        small_run: Path, stream, tmp_path) -> None:
    # a row of no sequence had no filter: its fused columns were np.empty's leftovers
    holes = stream.astype({"wheel": object})
    holes.loc[130, "wheel"] = None
    for refuse in (lambda: _whole_log(small_run, holes, tmp_path),
                   lambda: _streamed(OnlineEstimator.from_run(small_run), holes)):
        with pytest.raises(DataError, match=r"row \d+, column 'wheel': no value; the filter "
                                            r"runs per run_id and wheel.*--fuse vehicle"):
            refuse()
    config = EstimateConfig(invalid_rows="skip")
    est = OnlineEstimator.from_run(small_run, config)
    got = _streamed(est, holes)
    want = _whole_log(small_run, holes, tmp_path, config)
    bad = np.arange(len(holes)) == 130
    assert np.array_equal(got["valid"].to_numpy(), ~bad)
    assert np.array_equal(want["valid"].to_numpy(), ~bad)
    assert got.loc[bad, ["mu_mean", "mu_fused_mean", "mu_fused_sd"]].isna().all().all()
    _assert_same(got[~bad].reset_index(drop=True), want[~bad].reset_index(drop=True))
    assert est.summary.to_dict()["invalid"] == {"wheel missing": 1}
    # fused per vehicle the wheel names no sequence: the row is estimated as any other
    vehicle = EstimateConfig(fuse="vehicle")
    got = _streamed(OnlineEstimator.from_run(small_run, vehicle), holes)
    _assert_same(got, _whole_log(small_run, holes, tmp_path, vehicle))
    assert np.isfinite(got.loc[bad, "mu_fused_mean"]).all()


def test_a_wheel_written_two_ways_is_warned_of_as_by_rfe_estimate(small_run: Path,
                                                                 stream) -> None:
    est = OnlineEstimator.from_run(small_run)
    _streamed(est, stream)
    assert "alike_names" not in {w.kind for w in est.warnings()}
    cased = stream.copy()
    cased.loc[cased.index[-40:][cased["wheel"].iloc[-40:] == "FL"], "wheel"] = "fl"
    est = OnlineEstimator.from_run(small_run)
    _streamed(est, cased)
    (w,) = [w for w in est.warnings() if w.kind == "alike_names"]
    assert "(wheel 'FL' / 'fl' in run_id " in w.text


def test_rows_without_a_reference_friction_are_answered_and_not_scored(small_run: Path,
                                                                       stream) -> None:
    full = OnlineEstimator.from_run(small_run)
    want = _streamed(full, stream)
    holes = stream.copy()
    holes.loc[holes.index % 2 == 0, "mu"] = np.nan
    est = OnlineEstimator.from_run(small_run)
    got = _streamed(est, holes)
    assert got.drop(columns="mu").equals(want.drop(columns="mu"))
    assert est.summary.to_dict()["rows_scored"] == holes["mu"].notna().sum() < len(holes)


def test_a_stream_of_the_runs_training_rows_is_counted_and_warned_of_as_the_log(
        small_run: Path, small_dataset: Path, stream, tmp_path) -> None:
    # rfe estimate says when a log holds the run's training rows (a score on them is no
    # held-out figure); the online estimator had not looked (stop 57 noted it), now it does
    # as the whole log's estimate does, and a stream of held-out rows gets no such warning
    train = pd.read_parquet(small_dataset / "train.parquet")
    own = train[train["run_id"] == train["run_id"].iloc[0]]
    own = own.sort_values(["t", "wheel"], kind="stable")
    own = own[own["t"].isin(np.sort(own["t"].unique())[:30])].reset_index(drop=True)
    est = OnlineEstimator.from_run(small_run)
    assert est.trained is not None
    _streamed(est, own, 5)
    got = est.summary.to_dict()
    run = load_run(small_run)
    src = tmp_path / "own.parquet"
    own.to_parquet(src)
    want = estimate_log(run.model, run.guide, src, tmp_path / "est.parquet",
                        tuple(run.config["model"]["observe"]), EstimateConfig(),
                        states=run_state_range(run), trained=run_training_rows(run)).to_dict()
    assert got["rows_training"] == want["rows_training"] == len(own)
    assert "training_rows" in {w.kind for w in est.warnings()}
    held_out = OnlineEstimator.from_run(small_run)
    _streamed(held_out, stream, 5)
    assert held_out.summary.to_dict()["rows_training"] == 0
    assert "training_rows" not in {w.kind for w in held_out.warnings()}
