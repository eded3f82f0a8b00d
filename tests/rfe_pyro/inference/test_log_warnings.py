"""log_warnings: each field check fires from its threshold and not below it."""

from __future__ import annotations

import pytest

from rfe_pyro.data.state_range import BEYOND, StateRange
from rfe_pyro.inference.log_warnings import (
    BELOW_ZERO_WARN_SHARE,
    BEYOND_WARN_SHARE,
    MISFIT_WARN_SHARE,
    TRAINING_WARN_SHARE,
    WARNING_KINDS,
    ZERO_FORCE_WARN_SHARE,
    log_warnings,
)

_STATES = StateRange(kappa_max=0.3, alpha_max=0.2, fz_min=2000.0, fz_max=7000.0,
                     fz_median=4000.0, rows=10_000)


def _summary(**given) -> dict:
    s = {"rows": 10_000, "rows_below_zero": 0, "rows_misfit": 0, "rows_constant_load": 0,
         "rows_beyond_training": 0, "beyond_training": dict.fromkeys(BEYOND, 0),
         "load_median": 4000.0}
    return {**s, **given}


def test_a_clean_log_has_no_warning_and_a_run_without_states_a_note() -> None:
    assert log_warnings(_summary(), _STATES) == []
    (w,) = log_warnings(_summary(), None, "runs/old")
    assert (w.kind, w.level) == ("no_states", "note") and w.text.startswith("runs/old ")


@pytest.mark.parametrize(("field", "below", "at", "kind"), [
    ("rows_below_zero", 0, int(BELOW_ZERO_WARN_SHARE * 10_000), "below_zero"),
    ("rows_misfit", int(MISFIT_WARN_SHARE * 10_000) - 1, int(MISFIT_WARN_SHARE * 10_000),
     "misfit"),
    ("rows_constant_load", 0, 1, "constant_load"),
])
def test_each_count_warns_from_its_threshold(field: str, below: int, at: int,
                                             kind: str) -> None:
    assert log_warnings(_summary(**{field: below}), _STATES) == []
    (w,) = log_warnings(_summary(**{field: at}), _STATES)
    assert (w.kind, w.level) == (kind, "warning")
    rows = "row" if at == 1 else "rows"
    assert w.line().startswith(f"warning: {at:,} {rows} ({100 * at / 10_000:.1f} %)")


def test_a_few_medians_below_zero_are_a_note() -> None:
    # a clean log of the run's own kind has a few (its estimator's error at low friction)
    for n in (1, int(BELOW_ZERO_WARN_SHARE * 10_000) - 1):
        (w,) = log_warnings(_summary(rows_below_zero=n), _STATES)
        assert (w.kind, w.level) == ("below_zero", "note")


def test_a_likelihood_without_a_cdf_is_not_judged() -> None:
    assert log_warnings(_summary(rows_misfit=None), _STATES) == []


def test_invalid_rows_name_their_faults() -> None:
    (w,) = log_warnings(_summary(rows_invalid=3, invalid={"NaN": 2, "Fz <= 0": 1}), _STATES)
    assert w.kind == "invalid" and "(NaN 2, Fz <= 0 1)" in w.text
    assert w.text.endswith("the filter fused the others")
    (w,) = log_warnings(_summary(rows_invalid=10_000, invalid={"NaN": 10_000}), _STATES)
    assert w.text.endswith("no row of the log could be estimated")  # no others (stop 57)


def test_rows_beyond_are_a_note_until_their_share_or_the_loads_unit_says_more() -> None:
    few = int(BEYOND_WARN_SHARE * 10_000) - 1
    ways = dict.fromkeys(BEYOND, 0)
    (note,) = log_warnings(_summary(rows_beyond_training=few,
                                    beyond_training={**ways, BEYOND[0]: few}), _STATES)
    assert (note.kind, note.level) == ("beyond_training", "note")
    (warn,) = log_warnings(_summary(rows_beyond_training=few + 1,
                                    beyond_training={**ways, BEYOND[0]: few + 1}), _STATES)
    assert warn.level == "warning"
    # a log in kgf: every load below the training's, named with its unit, at any share
    (kgf,) = log_warnings(_summary(rows_beyond_training=few, load_median=4000 / 9.80665,
                                   beyond_training={**ways, BEYOND[2]: few}), _STATES)
    assert kgf.level == "warning" and "kgf" in kgf.text


def test_the_kinds_come_in_their_order() -> None:
    s = _summary(rows_below_zero=5, rows_misfit=500, rows_constant_load=7, rows_invalid=1,
                 invalid={"NaN": 1}, rows_beyond_training=500,
                 beyond_training=dict.fromkeys(BEYOND, 500),
                 alike_names=[{"wheel": ["FL", "fl"]}], rows_training=3,
                 unmapped_columns={"t": "Time"}, zero_force={"Fy": 500})
    assert [w.kind for w in log_warnings(s, _STATES)] == list(WARNING_KINDS[:-1])


def test_optional_columns_under_other_names_are_warned_of_where_the_estimate_uses_them(
        small_run, small_dataset, tmp_path) -> None:
    # a log with Time, Wheel and RunID columns had been fused as one sequence at the
    # nominal rate without a word (stop 58)
    import pandas as pd

    from rfe_pyro.inference.estimate import EstimateConfig, estimate_log
    from rfe_pyro.inference.online import OnlineEstimator
    from rfe_pyro.inference.workflow import load_run

    run = load_run(small_run)
    observe = tuple(run.config["model"]["observe"])
    df = pd.read_parquet(small_dataset / "test.parquet").head(400)
    src = tmp_path / "log.parquet"
    df.rename(columns={"t": "Time", "wheel": "Wheel", "mu": "Friction"}).to_parquet(src)
    said = {}
    for fuse in ("wheel", "vehicle", "none"):
        s = estimate_log(run.model, run.guide, src, tmp_path / f"{fuse}.parquet", observe,
                         EstimateConfig(fuse=fuse)).to_dict()
        found = [w for w in log_warnings(s, None) if w.kind == "unmapped_columns"]
        said[fuse] = s.get("unmapped_columns")
        assert len(found) == 1 and found[0].level == "warning"
    assert said == {"wheel": {"wheel": "Wheel", "t": "Time", "mu": "Friction"},
                    "vehicle": {"t": "Time", "mu": "Friction"}, "none": {"mu": "Friction"}}
    (w,) = [w for w in log_warnings({**s, "unmapped_columns": said["wheel"]}, None)
            if w.kind == "unmapped_columns"]
    assert w.text.startswith("the log's columns 'Wheel' for wheel, 'Time' for t, 'Friction' "
                             "for mu look like the schema's")
    assert w.text.endswith("map them with --columns wheel=Wheel,t=Time,mu=Friction (in Python: "
                           "columns={'wheel': 'Wheel', 't': 'Time', 'mu': 'Friction'}), or "
                           "rename them in the log")
    # mapped, nothing is said; online the same rows are found the same way
    s = estimate_log(run.model, run.guide, src, tmp_path / "mapped.parquet", observe,
                     EstimateConfig(columns={"t": "Time", "wheel": "Wheel", "mu": "Friction"})
                     ).to_dict()
    assert "unmapped_columns" not in s
    est = OnlineEstimator.from_run(small_run)
    est.update(df.rename(columns={"t": "Time", "wheel": "Wheel"}).head(4))
    assert [w.kind for w in est.warnings()][:1] == ["unmapped_columns"]


def test_training_rows_scored_warn_from_their_share_and_unscored_ones_are_a_note() -> None:
    at = int(TRAINING_WARN_SHARE * 8_000)
    (w,) = log_warnings(_summary(rows_training=at, rows_scored=8_000,
                                 rows_scored_training=at), _STATES, "runs/x")
    assert (w.kind, w.level) == ("training_rows", "warning")
    assert "training file of runs/x" in w.text and "no held-out figure" in w.text
    (w,) = log_warnings(_summary(rows_training=at, rows_scored=8_000,
                                 rows_scored_training=at - 1), _STATES)
    assert w.level == "note"
    (w,) = log_warnings(_summary(rows_training=10_000), _STATES)  # no mu: nothing scored
    assert w.level == "note" and "scored" not in w.text
    assert log_warnings(_summary(rows_training=0, rows_scored=8_000,
                                 rows_scored_training=0), _STATES) == []


def test_a_runs_own_baseline_is_quoted_and_an_older_run_gets_the_demos() -> None:
    # the text only: the thresholds stay, so a run with a high baseline is not silenced
    s = _summary(rows_misfit=200, rows_below_zero=300)
    baseline = {"rows": 5000, "misfit_share": 0.0012, "below_zero_share": 0.0004}
    below, misfit = log_warnings(s, _STATES, baseline=baseline)
    assert "this run on its own validation rows 0.12 %" in misfit.text
    assert "this run on its own validation rows 0.04 %" in below.text
    assert misfit.level == below.level == "warning"
    old_below, old_misfit = log_warnings(s, _STATES)
    assert "the demo's run on its own test rows" in old_misfit.text
    assert "validation rows" not in old_below.text and "validation rows" not in old_misfit.text


def test_a_run_records_the_checks_shares_on_its_own_validation_rows(small_run,
                                                                     small_dataset) -> None:
    import pandas as pd

    from rfe_pyro import load_run
    from rfe_pyro.inference.estimate import MISFIT_Z, estimate_rows
    from rfe_pyro.inference.fusion_fit import validation_log

    run = load_run(small_run)
    got = run.history["field_baseline"]
    rows = validation_log(pd.read_parquet(small_dataset / "train.parquet"),
                          run.config["train"])
    out, _ = estimate_rows(run.model, run.guide, rows, tuple(run.config["model"]["observe"]))
    assert got["rows"] == len(rows) > 0
    assert got["misfit_share"] == pytest.approx(float((out["force_z"] > MISFIT_Z).mean()))
    assert got["below_zero_share"] == pytest.approx(float((out["mu_q50"] < 0).mean()))


def test_an_older_run_measures_its_baseline_on_its_training_file_or_has_none(
        small_run) -> None:
    import dataclasses

    from rfe_pyro import load_run
    from rfe_pyro.inference.workflow import run_field_baseline

    run = load_run(small_run)
    recorded = run_field_baseline(run)
    assert recorded is not None and recorded == run.history["field_baseline"]
    history = {k: v for k, v in run.history.items() if k != "field_baseline"}
    older = dataclasses.replace(run, history=history)
    measured = run_field_baseline(older)
    assert measured is not None and measured["rows"] == recorded["rows"] > 0
    assert measured == pytest.approx(recorded)
    data = {**run.config["data"], "files": {}}  # its training file not found
    assert run_field_baseline(dataclasses.replace(older, config={**run.config,
                                                                 "data": data})) is None


def test_names_written_two_ways_are_spelled_out_a_few_at_a_time() -> None:
    groups = [{"run_id": [3], "wheel": [w, w.lower()]} for w in ("FL", "FR", "RL", "RR")]
    (w,) = log_warnings(_summary(alike_names=groups[:1]), _STATES)
    assert (w.kind, w.level) == ("alike_names", "warning")
    assert w.text.startswith("1 name is written more than one way, differing only in case or "
                             "spaces (wheel 'FL' / 'fl' in run_id 3): ")
    assert w.text.endswith("write each wheel one way throughout the log (or fuse per "
                           "vehicle: --fuse vehicle)")
    (w,) = log_warnings(_summary(alike_names=groups), _STATES)
    assert w.text.startswith("4 names are") and "RL' / 'rl' in run_id 3; and 1 more)" in w.text
    (w,) = log_warnings(_summary(alike_names=[{"run_id": ["a1", "A1 "]}]), _STATES)
    assert "(run_id 'a1' / 'A1 ')" in w.text and w.text.endswith("write each run_id one way "
                                                                  "throughout the log")


def test_forces_of_exactly_zero_warn_from_their_share_and_are_counted_per_force(
        small_run, small_dataset, tmp_path) -> None:
    # a log whose Fy channel a logger filled with 0 (or a standing vehicle) had been
    # estimated without a word: the model reads 0 as a measured force (stop 58)
    import pandas as pd

    from rfe_pyro.inference.estimate import EstimateConfig, estimate_log
    from rfe_pyro.inference.online import OnlineEstimator
    from rfe_pyro.inference.workflow import load_run

    at = int(ZERO_FORCE_WARN_SHARE * 10_000)
    assert [w.kind for w in log_warnings(_summary(zero_force={"Fy": at - 1}), _STATES)] == []
    (w,) = log_warnings(_summary(zero_force={"Fx": 3, "Fy": at}), _STATES)
    assert w.kind == "zero_force" and w.text.startswith(
        "100 rows (1.0 %) have an observed force of exactly 0 (Fx on 3, Fy on 100)")
    run = load_run(small_run)
    observe = tuple(run.config["model"]["observe"])
    df = pd.read_parquet(small_dataset / "test.parquet").head(400)
    src = tmp_path / "log.parquet"
    for fy, want in ((df["Fy"], None), (df["Fy"].where(df.index % 4 != 0, 0.0), {"Fy": 100})):
        df.assign(Fy=fy).to_parquet(src)
        s = estimate_log(run.model, run.guide, src, tmp_path / "out.parquet", observe,
                         EstimateConfig()).to_dict()
        assert s.get("zero_force") == want
        assert ("zero_force" in [w.kind for w in log_warnings(s, None)]) == (want is not None)
    est = OnlineEstimator.from_run(small_run)
    est.update(df.assign(Fx=0.0).head(8))
    assert est.summary.to_dict()["zero_force"] == {"Fx": 8}
