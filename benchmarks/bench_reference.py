"""NUTS seconds per row vs amortized inference seconds per row on the same rows, and the ratio.

Run: .venv/bin/python benchmarks/bench_reference.py [--run RUN_DIR] [--points 50]
(without a run directory, a small run is simulated and trained first, not timed).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from rfe_pyro import load_run
from rfe_pyro.cli import main as rfe
from rfe_pyro.data.io import load_table
from rfe_pyro.data.tensors import TireData
from rfe_pyro.references.nuts import run_nuts, select_rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--run", type=Path, default=Path("runs/bench/run"))
    ap.add_argument("--points", type=int, default=50)
    ap.add_argument("--warmup", type=int, default=300)
    ap.add_argument("--draws", type=int, default=500)
    args = ap.parse_args()
    if not (args.run / "manifest.json").exists():
        data = args.run.parent / "data"
        rfe(["simulate", "--out", str(data), "--scale", "small", "--quiet", "--no-figures"])
        rfe(["train", str(data), "--out", str(args.run), "--steps", "3000", "--quiet"])
    run = load_run(args.run)
    test = TireData.from_frame(load_table(Path(run.config["data"]["path"]).parent /
                                          "test.parquet"))
    sub = test.subset(select_rows(test, args.points))
    nuts = run_nuts(run.model, sub, chains=1, warmup=args.warmup, draws=args.draws)
    with torch.no_grad():
        run.guide.posterior(sub.inputs, sub.obs)  # warm-up
        reps = 200
        t0 = time.perf_counter()
        for _ in range(reps):
            q = run.guide.posterior(sub.inputs, sub.obs)
            q.mean, q.stddev  # noqa: B018 - the read-out is part of the answer
        vi = (time.perf_counter() - t0) / reps
    n = len(sub)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, rows {n}, "
          f"NUTS 1 chain x ({args.warmup} warmup + {args.draws} draws)")
    print(f"{'method':>10} {'s per row':>12}")
    print(f"{'NUTS':>10} {nuts.seconds / n:12.4g}")
    print(f"{'amortized':>10} {vi / n:12.4g}")
    print(f"ratio NUTS / amortized: {nuts.seconds / vi:,.0f}")


if __name__ == "__main__":
    main()
