"""rfe evaluate on the small run: the report's keys, the figures, sane references."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from rfe_pyro.cli import main

KEYS = ["test.mu.msll", "test.mu.mae", "test.mu.coverage.68", "test.mu.coverage.95",
        "test.mu.coverage.99", "test.Fx.coverage.68", "test.Fx.coverage.95",
        "test.Fx.coverage.99", "test.Fy.coverage.68", "test.Fy.coverage.95",
        "test.Fy.coverage.99", "oracle.mu.msll", "oracle.mu.mae", "oracle_clean.mu.msll",
        "deterministic.mu.mae", "grid.mu.msll", "grid.mu.mae"]


@pytest.fixture(scope="module")
def page(tmp_path_factory) -> Path:
    """A results page that another command wrote a section of already."""
    from rfe_pyro.data.validation import write_section

    path = tmp_path_factory.mktemp("docs") / "results.md"
    write_section(path, "study", "the study's table")
    return path


@pytest.fixture(scope="module")
def run_dir(small_run: Path, tmp_path_factory) -> Path:
    """This module's own copy of the session's run: its evaluation is written there, not
    into the run that other tests (in other workers, in any order) copy."""
    return Path(shutil.copytree(small_run, tmp_path_factory.mktemp("runs") / small_run.name))


@pytest.fixture(scope="module")
def evaluated(run_dir: Path, small_dataset: Path, page: Path) -> dict:
    assert main(["evaluate", str(run_dir), "--data", str(small_dataset), "--max-rows",
                 "1500", "--quiet", "--results", str(page)]) == 0
    return json.loads((run_dir / "eval" / "metrics.json").read_text())


def test_results_section_beside_the_others(evaluated: dict, page: Path, run_dir: Path,
                                           small_dataset: Path) -> None:
    import re

    text = page.read_text()
    assert "the study's table" in text and f"## Evaluation: evaluation {run_dir.name}" in text
    links = re.findall(r"!\[[^]]*\]\(([^)]+)\)", text)
    assert len(links) >= 5 and all((page.parent / link).is_file() for link in links)
    # a second write of the same section needs --force (nothing is written without it)
    before = text
    assert main(["evaluate", str(run_dir), "--data", str(small_dataset), "--max-rows",
                 "200", "--quiet", "--out", str(page.parent / "e2"), "--results",
                 str(page)]) == 2
    assert page.read_text() == before and not (page.parent / "e2").exists()


def _get(d: dict, dotted: str):
    for k in dotted.split("."):
        d = d[k]
    return d


@pytest.mark.parametrize("key", KEYS + [k.replace("test.", "train.") for k in KEYS[:11]])
def test_metrics_json_has_key(evaluated: dict, key: str) -> None:
    v = _get(evaluated, key)
    assert isinstance(v, float)
    if ".coverage." in key:
        assert 0.0 <= v <= 1.0


def test_references_are_ordered_sensibly(evaluated: dict) -> None:
    # perfect slip sensors cannot hurt; the fair oracle is calibrated on its own terms
    assert evaluated["oracle_clean"]["mu"]["msll"] <= evaluated["oracle"]["mu"]["msll"] + 0.05
    assert abs(evaluated["oracle"]["mu"]["coverage"]["95"] - 0.95) < 0.05
    assert "gap_to_oracle" in evaluated


def test_coverage_spread_over_the_test_runs(evaluated: dict) -> None:
    # the small dataset's test split has several runs: each method's coverage has a spread
    # over them, its interval around the coverage itself
    for key in ("test", "oracle"):
        mu = evaluated[key]["mu"]
        sp = mu["coverage_spread"]
        assert sp["runs"] > 1 and sp["68"]["sd"] > 0
        lo, hi = sp["68"]["interval"]
        assert lo <= 100 * mu["coverage"]["68"] <= hi


def test_report_and_figures(run_dir: Path, evaluated: dict) -> None:
    ev = run_dir / "eval"
    report = (ev / "report.md").read_text()
    assert "| 68 % |" in report and "paper 68 %" in report and "oracle, noisy inputs" in report
    assert "Test coverage's spread over the" in report
    for name in ("fig4_slip_bins.png", "fig5_force_bins.png", "fig6_error_hist.png",
                 "fig9_tire_fit.png", "calibration.png"):
        assert (ev / name).read_bytes()[:4] == b"\x89PNG"


def test_evaluate_refuses_a_tampered_run(small_run: Path, tmp_path: Path, capsys) -> None:
    run = tmp_path / "r"
    shutil.copytree(small_run, run)
    (run / "model.pt").write_bytes(b"junk")
    assert main(["evaluate", str(run)]) == 2
    assert "model.pt" in capsys.readouterr().err


def test_the_report_says_how_the_priors_population_weight_was_fitted() -> None:
    from rfe_pyro.evaluation.report import prior_lines

    cal = {"population_weight": 0.2616, "fit": "cross_fit", "folds": 10, "grouped_by": "runs",
           "rule": "auto: 2 held-out runs, fewer than 10"}
    line = prior_lines({"prior_calibration": cal})[0]
    assert "w = 0.262" in line and line.endswith(
        "out of fold (10 folds of runs; auto: 2 held-out runs, fewer than 10).")
    held = prior_lines({"prior_calibration": {"population_weight": 0.1, "fit": "held_out"}})
    assert held[0].endswith("fitted to the held-out runs' labels.")
    rule = {"population_weight": 0.1, "fit": "held_out",
            "rule": "auto: 10 held-out runs, at least 10"}
    assert prior_lines({"prior_calibration": rule})[0].endswith(
        "the held-out runs' labels (auto: 10 held-out runs, at least 10).")
    assert prior_lines({}) == [] and prior_lines({"prior_calibration": {}}) == []


def test_rfe_train_and_the_report_word_the_population_fit_alike() -> None:
    from rfe_pyro.evaluation.report import population_fit_clause, prior_lines

    cal = {"population_weight": 0.2616, "fit": "cross_fit", "folds": 10, "grouped_by": "runs",
           "rule": "auto: 2 held-out runs, fewer than 10", "rows": 12345}
    assert population_fit_clause(cal, rows=True) == (
        "every run's labels out of fold (12,345 rows; 10 folds of runs; auto: 2 held-out "
        "runs, fewer than 10)")
    assert population_fit_clause(cal) in prior_lines({"prior_calibration": cal})[0]
    assert population_fit_clause({**cal, "fold_rates": "schedule"}) == (
        "every run's labels out of fold (10 folds of runs at the run's learning rates; auto: "
        "2 held-out runs, fewer than 10)")
    assert population_fit_clause({**cal, "fold_rates": "first"}) == population_fit_clause(cal)
    held = {"population_weight": 0.1, "fit": "held_out", "rows": 800}
    assert population_fit_clause(held, rows=True) == "the held-out runs' labels (800 rows)"
    assert population_fit_clause(held) == "the held-out runs' labels"


def test_the_test_rows_beyond_the_training_states_are_scored_apart(evaluated: dict,
                                                                  run_dir: Path) -> None:
    from rfe_pyro import load_run

    b = evaluated["beyond_training"]
    assert b["states"] == load_run(run_dir).config["data"]["states"]
    parts = [b[k]["rows"] for k in ("within", "beyond") if k in b]
    assert sum(parts) == evaluated["test"]["rows"] and b["rows"] <= sum(b["ways"].values())
    report = (run_dir / "eval" / "report.md").read_text()
    assert ("None of the" in report) if b["rows"] == 0 else ("test rows (" in report)


def test_rows_beyond_are_scored_apart_both_ways() -> None:
    # within the box a calibrated posterior (uniform PIT), beyond it one that misses every
    # row (PIT at the tail): the two coverages come apart, and the report says which is which
    import numpy as np
    import pandas as pd

    from rfe_pyro.data.state_range import StateRange
    from rfe_pyro.evaluation.evaluate import beyond_training
    from rfe_pyro.evaluation.report import beyond_lines

    rng = np.random.default_rng(0)
    n = 4000
    table = pd.DataFrame({"kappa": rng.normal(0, 0.05, n), "alpha": rng.normal(0, 0.05, n),
                          "Fz": rng.uniform(2000, 6000, n), "mu": 0.5,
                          "mu_loc": 0.5 + rng.normal(0, 0.05, n), "mu_pit": rng.uniform(0, 1, n)})
    states = StateRange.of_frame(table)
    none = beyond_training(table, states)
    assert none["rows"] == 0 and "beyond" not in none
    assert abs(none["within"]["coverage"]["95"] - 0.95) < 0.02
    assert beyond_lines({"beyond_training": none})[0].startswith("None of the 4,000 test rows")
    heavy = table.index[:400]
    table.loc[heavy, "Fz"] = 1.5 * states.fz_max
    table.loc[heavy, "mu_pit"] = 0.001
    b = beyond_training(table, states)
    assert b["ways"]["Fz above"] == b["rows"] == 400 and b["share"] == 0.1
    assert all(v == 0.0 for v in b["beyond"]["coverage"].values())
    assert abs(b["within"]["coverage"]["68"] - 0.68) < 0.03
    line = beyond_lines({"beyond_training": b})[0]
    assert f"{b['rows']:,} test rows" in line and "0.0 / 0.0 / 0.0 %" in line
    assert "extrapolations" in line


def test_metrics_carry_the_trainings_records_without_its_timings() -> None:
    # one seed's evaluations are the same bytes: what the training found comes along, how
    # long it took does not (two demos of one seed differed in prior_calibration.seconds)
    from rfe_pyro.evaluation.workflow import training_records

    history = {"convergence": {"converged": True, "seconds": 3.0},
               "prior_calibration": {"population_weight": 0.26, "seconds": 16.3},
               "guide_fit": {"convergence": {"converged": True},
                             "envelope_check": {"envelope_kl_mean": 0.1}, "seconds": 150.0,
                             "workers": 1},
               "seconds": 212.9}
    got = training_records(history)
    assert got == {"training": {"converged": True}, "guide_refit": {"converged": True},
                   "prior_calibration": {"population_weight": 0.26},
                   "envelope_check": {"envelope_kl_mean": 0.1}}
    # a run without a refit or a learned prior: the fit's record alone
    assert training_records({"convergence": {"converged": False}}) == {
        "training": {"converged": False}}
