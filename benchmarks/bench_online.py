"""The online estimator (`rfe_pyro.inference.online.OnlineEstimator`) in a real-time loop:
the time of each call with one instant (every wheel's row) and with blocks of instants, one
thread, per fusion mode, and the answers' largest difference from `rfe estimate` on the
same rows as one log (which the tests hold to 1e-8 fused; 1e-5 per sample, where one row's
networks and 1,024 rows' may differ in the last bits).

Run: .venv/bin/python benchmarks/bench_online.py [RUN ...] [--log LOG] [--instants 1 10 50]
        [--runs K] [--results docs/results.md --section "online estimator"]

RUN: run folders of rfe train (default runs/demo/run; e.g. the demo's on two seeds); LOG: a
log with t and wheel (default each run's own test split); the first K runs of the log
(default 3) are streamed, each sequence in time order, one call per block of instants.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from _page import add_page_arguments, check_page, write_page  # the helper beside this script

from rfe_pyro.data.provenance import resolve_data
from rfe_pyro.inference.estimate import EstimateConfig, estimate_log
from rfe_pyro.inference.online import OnlineEstimator
from rfe_pyro.inference.workflow import load_run, run_state_range

_HEADER = ["| run | fuse | instants a call | calls | rows | median ms a call | 99th "
           "percentile ms | ms an instant | instants a second | largest difference from "
           "rfe estimate: per sample / fused |", "|---|---|---|---|---|---|---|---|---|---|"]
_FUSED = ("mu_fused_mean", "mu_fused_sd", "mu_fused_q05", "mu_fused_q50", "mu_fused_q95")
_PER_SAMPLE = ("mu_mean", "mu_sd", "mu_q05", "mu_q50", "mu_q95")


def _stream(log: Path, runs: int) -> pd.DataFrame:
    df = pd.read_parquet(log) if log.suffix == ".parquet" else pd.read_csv(log)
    keep = df["run_id"].drop_duplicates().iloc[:runs]
    df = df[df["run_id"].isin(keep)]
    return df.sort_values(["run_id", "t", "wheel"], kind="stable").reset_index(drop=True)


def _timed(run, states, df: pd.DataFrame, config: EstimateConfig, instants: int,
           ) -> tuple[pd.DataFrame, np.ndarray]:
    est = OnlineEstimator(run.model, run.guide, tuple(run.config["model"]["observe"]), config,
                          states)  # fresh filters; the run loaded once
    keys = df["run_id"].astype(str) + "@" + df["t"].astype(str)
    starts = np.flatnonzero(np.r_[True, keys.to_numpy()[1:] != keys.to_numpy()[:-1]])
    bounds = [*starts[::instants], len(df)]
    outs, took = [], []
    for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
        block = df.iloc[lo:hi]
        t0 = time.perf_counter()
        outs.append(est.update(block))
        took.append(time.perf_counter() - t0)
    return pd.concat(outs, ignore_index=True), np.array(took)


def _run_rows(run_dir: Path, args: argparse.Namespace) -> list[str]:
    """One run's table rows: each fusion mode and block size, timed and compared."""
    run = load_run(run_dir)
    log = args.log or resolve_data(run.config["data"], run_dir, "test")
    df = _stream(log, args.runs)
    seed = run.config["train"]["seed"]
    states = run_state_range(run)
    rows = []
    with tempfile.TemporaryDirectory() as d:
        src, out = Path(d) / "log.parquet", Path(d) / "est.parquet"
        df.to_parquet(src)
        for fuse in ("wheel", "vehicle"):
            config = EstimateConfig(fuse=fuse)
            estimate_log(run.model, run.guide, src, out, tuple(run.config["model"]["observe"]),
                         config, states=states)
            want = pd.read_parquet(out)
            for k in args.instants:
                got, took = _timed(run, states, df, config, k)
                per = max(float(np.max(np.abs(got[c] - want[c]))) for c in _PER_SAMPLE)
                fused = max(float(np.max(np.abs(got[c] - want[c]))) for c in _FUSED)
                took = took[3:] if len(took) > 10 else took  # the first calls warm up
                med = 1e3 * float(np.median(took))
                rows.append(
                    f"| {run_dir.parent.name}/{run_dir.name} (seed {seed}) | {fuse} | {k} | "
                    f"{len(took):,} | {len(df):,} | {med:.1f} | "
                    f"{1e3 * np.quantile(took, 0.99):.1f} | {med / k:.2f} | "
                    f"{1e3 * k / med:,.0f} | {per:.1e} / {fused:.1e} |")
                print(rows[-1], flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dirs", metavar="RUN", type=Path, nargs="*",
                    default=[Path("runs/demo/run")], help="run folders of rfe train")
    ap.add_argument("--log", type=Path, help="default: the run's test split")
    ap.add_argument("--instants", type=int, nargs="+", default=[1, 10, 50])
    ap.add_argument("--runs", type=int, default=3, help="runs of the log streamed")
    add_page_arguments(ap, "online estimator")
    args = ap.parse_args()
    check_page(args)
    torch.set_num_threads(1)  # the loop's one core, as rfe estimate
    lines = list(_HEADER)
    for run_dir in args.run_dirs:
        lines += _run_rows(run_dir, args)
    log = args.log.name if args.log else "each run's test split"
    about = (f": the first {args.runs} runs of {log} streamed, one thread, every call timed "
             "(the first three left out); an instant is one t's rows, one per wheel. A "
             "real-time loop keeps up where the instants a second exceed the logger's rate; "
             "blocks trade latency (a block's span) for throughput.")
    write_page(args, "Online estimator", about, lines)


if __name__ == "__main__":
    main()
