"""The field checks of `rfe estimate` on a run's own logs and on logs it was not trained for:
what each mistake or mismatch does to the estimates, and whether the check meant for it
says so.

Per run, its own test split as logged, its training split, its validation runs (the field
baseline that `rfe train` records and `rfe estimate` quotes), and three mistakes of the test
split: ``t`` in milliseconds (read as seconds with the time-step check switched off, to
show what the filter makes of it; then as `rfe estimate` reads it: refused, and read right
with ``--time-unit ms``), a static load (each wheel's median load in place of the measured
one), and every ``--data`` log with the true ``mu`` (another tire, a trailer campaign). Each
row gives the per-sample MAE and 90 % interval coverage, the fused (default filter) MAE,
the share of rows whose forces the run's tire model does not explain (``force_z`` > 3),
the share of rows on a static load, and the warnings `rfe estimate` prints
(:func:`rfe_pyro.inference.log_warnings.log_warnings`, its own judgement).

Run: .venv/bin/python benchmarks/field_checks.py RUN [RUN ...] [--data LOG ...]
        [--results docs/results.md --section "field checks"]

RUN: run folders of `rfe train` (e.g. `rfe demo`'s on two seeds).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path
from unittest import mock

import pandas as pd
import torch
from _page import (  # the helper beside this script
    add_page_arguments,
    add_runs_and_logs,
    check_page,
    write_page,
)

from rfe_pyro.data.provenance import resolve_data
from rfe_pyro.data.validation import DataError
from rfe_pyro.inference import estimate as estimate_module
from rfe_pyro.inference.estimate import EstimateConfig, estimate_log
from rfe_pyro.inference.fusion_fit import validation_log
from rfe_pyro.inference.log_warnings import (
    BELOW_ZERO_WARN_SHARE,
    BEYOND_WARN_SHARE,
    MISFIT_WARN_SHARE,
    log_warnings,
)
from rfe_pyro.inference.workflow import load_run, run_field_baseline, run_state_range

_HEADER = ["| run | log | rows | per sample: MAE | per sample: 90 % coverage (%) | fused: MAE "
           "| fused: 90 % coverage (%) | force_z > 3 (%) | static load (%) | rfe estimate "
           "warns of |", "|---|---|---|---|---|---|---|---|---|---|"]


def _row(run, states, name: str, log: Path, tmp: Path, config: EstimateConfig,
         check_time: bool = True) -> str:
    observe = tuple(run.config["model"]["observe"])
    out = tmp / "est.parquet"
    seed = run.config["train"]["seed"]
    head = f"| {run.run_dir.parent.name}/{run.run_dir.name} (seed {seed}) | {name} |"
    try:
        if check_time:
            summary = estimate_log(run.model, run.guide, log, out, observe, config,
                                   states=states)
        else:  # what the filter makes of the log without the check: the mistake's cost
            with mock.patch.object(estimate_module, "check_time_step", lambda t, rows: None):
                summary = estimate_log(run.model, run.guide, log, out, observe, config,
                                       states=states)
    except DataError as exc:
        said = "; ".join(str(exc).split("; ")[:2])  # what it found and what it looks like
        return f"{head} - | - | - | - | - | - | - | refused: {said} |"
    s = summary.to_dict()
    misfit = "-" if s["rows_misfit"] is None else f"{100 * s['rows_misfit'] / s['rows']:.2f}"
    warned = [w.kind for w in log_warnings(s, states) if w.level == "warning"]
    said = (", ".join(warned) or "no warning") + ("" if check_time else
                                                  " (time-step check off)")
    return (f"{head} {s['rows']:,} | {s['mae']:.3f} | {100 * s['coverage_90']:.1f} | "
            f"{s['fused_mae']:.3f} | {100 * s['fused_coverage_90']:.1f} | "
            f"{misfit} | {100 * s['rows_constant_load'] / s['rows']:.1f} | {said} |")


def _validation_runs(run, train: Path, tmp: Path) -> Path:
    """The rows of the runs ``run`` held out of its training, as a log; its recorded field
    baseline (or the one measured for an older run) must be what this log's row shows."""
    val = tmp / "validation.parquet"
    validation_log(pd.read_parquet(train), run.config["train"]).to_parquet(val)
    return val


def _mistakes(test: Path, tmp: Path) -> tuple[Path, Path]:
    """The test split with ``t`` in ms, and with each wheel's median load for its own."""
    df = pd.read_parquet(test)
    ms, static = tmp / "t_ms.parquet", tmp / "static_load.parquet"
    df.assign(t=df["t"] * 1000.0).to_parquet(ms)
    median = df.groupby(["run_id", "wheel"])["Fz"].transform("median")
    df.assign(Fz=median).to_parquet(static)
    return ms, static


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_runs_and_logs(ap)
    add_page_arguments(ap, "field checks")
    args = ap.parse_args()
    check_page(args)
    torch.set_num_threads(1)  # the networks are tiny: one thread, as rfe estimate
    lines = list(_HEADER)
    plain, in_ms = EstimateConfig(), EstimateConfig(time_unit="ms")
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for run_dir in args.runs:
            run = load_run(run_dir)
            states = run_state_range(run)
            test = resolve_data(run.config["data"], run_dir, "test")
            train = resolve_data(run.config["data"], run_dir, "train")
            ms, static = _mistakes(test, tmp)
            baseline = run_field_baseline(run)
            own = ("its validation runs (field baseline: force_z > 3 "
                   f"{100 * baseline['misfit_share']:.2f} %)")
            cases = [("its test split", test, plain, True),
                     ("its training split", train, plain, True),
                     (own, _validation_runs(run, train, tmp), plain, True),
                     ("test split, t in ms", ms, plain, False),
                     ("test split, t in ms", ms, plain, True),
                     ("test split, t in ms, --time-unit ms", ms, in_ms, True),
                     ("test split, static load", static, plain, True),
                     *((f"{p.parent.name}/{p.name}", p, plain, True) for p in args.data)]
            for name, log, config, check_time in cases:
                lines.append(_row(run, states, name, log, tmp, config, check_time))
                print(lines[-1], flush=True)
    about = (": per-sample read-outs and the default filter (`--fuse wheel`); the mistakes "
             "are made to the run's own test split (a sample in ms read as seconds with the "
             "time-step check switched off shows what the filter makes of it). The last "
             "column lists the warnings `rfe estimate` prints (`log_warnings`; notes left "
             "out): a static load on any row, forces the model does not explain from "
             f"{100 * MISFIT_WARN_SHARE:g} % of a log's rows, medians below zero from "
             f"{100 * BELOW_ZERO_WARN_SHARE:g} %, rows beyond the training states from "
             f"{100 * BEYOND_WARN_SHARE:g} %.")
    write_page(args, "Field checks", about, lines)


if __name__ == "__main__":
    main()
