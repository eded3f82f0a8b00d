"""Rows beyond a run's training states (`rfe estimate`'s ``beyond_training``), and how the
estimator does on them: per run and log, the share of rows beyond the box of the run's
training states (each way: |kappa|, |alpha|, loads below and above), and the per-sample
MAE, 90 % interval coverage and share of medians below zero on the rows within and beyond.

Run: .venv/bin/python benchmarks/beyond_training.py RUN [RUN ...] [--data LOG ...]
        [--results docs/results.md --section "beyond training"]

RUN: run folders of `rfe train` (e.g. `rfe demo`'s on two seeds). Each is scored on its own
test split, the same rows with loads and forces in kgf (a unit mistake that passes every
check of a table alone), and every ``--data`` log with the true ``mu`` (e.g. a
`rfe simulate --scenario trailer` test split: the same tire on a test trailer, at loads the
car never reaches).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd
from _page import (  # the helper beside this script
    add_page_arguments,
    add_runs_and_logs,
    check_page,
    write_page,
)

from rfe_pyro.data.provenance import resolve_data
from rfe_pyro.data.state_range import BEYOND
from rfe_pyro.inference.estimate import EstimateConfig, estimate_log
from rfe_pyro.inference.workflow import load_run, run_state_range

#: N per kgf
_KGF = 9.80665


def _scores(est: pd.DataFrame) -> str:
    """MAE, 90 % coverage and share of medians below zero of these rows, or a dash."""
    if est.empty:
        return "- | - | -"
    y = est["mu"].to_numpy()
    inside = (est["mu_q05"] <= y) & (y <= est["mu_q95"])
    return (f"{np.abs(est['mu_mean'] - y).mean():.3f} | {100 * inside.mean():.1f} | "
            f"{100 * (est['mu_q50'] < 0).mean():.1f}")


def row_for(run, name: str, log: Path, tmp: Path) -> str:
    observe = tuple(run.config["model"]["observe"])
    out = tmp / "est.parquet"
    s = estimate_log(run.model, run.guide, log, out, observe, EstimateConfig(fuse="none"),
                     states=run_state_range(run)).to_dict()
    est = pd.read_parquet(out)
    beyond = est["beyond_training"].to_numpy()
    ways = " / ".join(f"{100 * s['beyond_training'][w] / s['rows']:.1f}" for w in BEYOND)
    seed = run.config["train"]["seed"]
    return (f"| {run.run_dir.parent.name}/{run.run_dir.name} (seed {seed}) | {name} | "
            f"{s['rows']:,} | "
            f"{100 * beyond.mean():.1f} | {ways} | {_scores(est[~beyond])} | "
            f"{_scores(est[beyond])} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_runs_and_logs(ap)
    add_page_arguments(ap, "beyond training")
    args = ap.parse_args()
    check_page(args)
    lines = ["| run | log | rows | beyond (%) | by abs(kappa) / abs(alpha) / Fz below / Fz "
             "above (%) | within: MAE | within: 90 % coverage (%) | within: median < 0 (%) "
             "| beyond: MAE | beyond: 90 % coverage (%) | beyond: median < 0 (%) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for run_dir in args.runs:
            run = load_run(run_dir)
            test = resolve_data(run.config["data"], run_dir, "test")
            df = pd.read_parquet(test)
            kgf = tmp / "kgf.parquet"
            df.assign(**{c: df[c] / _KGF for c in ("Fz", "Fx", "Fy", "Mz") if c in df}
                      ).to_parquet(kgf)
            logs = [("its test split", test), ("its test split in kgf", kgf),
                    *((f"{p.parent.name}/{p.name}", p) for p in args.data)]
            for name, log in logs:
                lines.append(row_for(run, name, log, tmp))
                print(lines[-1], flush=True)
    about = (": a row is beyond where its |kappa|, |alpha| or load lies outside the range "
             "of the run's training rows (every training run, held-out ones included: the box "
             "its guide's refit and check span); per-sample read-outs, no fusion.")
    write_page(args, "Rows beyond the training states", about, lines)


if __name__ == "__main__":
    main()
