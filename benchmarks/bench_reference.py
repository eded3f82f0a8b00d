"""Reference samplers against each other and against amortized inference, on the same rows.

For each sampler: seconds per row and, against the exact posterior by quadrature, the
largest and the median W1 over the rows in posterior sds. Pyro's NUTS per row pays for
every leapfrog step of every row and chain, so it runs on the first ``--pyro-points`` rows
only (its seconds per row are what it would take on all of them).

Run: .venv/bin/python benchmarks/bench_reference.py [--run RUN_DIR] [--points 200]
     [--pyro-points 10] [--workers 2]
(without a run directory, a small run is simulated and trained first, not timed).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from rfe_pyro import load_run
from rfe_pyro.cli import main as rfe
from rfe_pyro.cli.threads import set_threads
from rfe_pyro.data.tensors import TireData
from rfe_pyro.evaluation.workflow import run_data
from rfe_pyro.references import diagnostics as D
from rfe_pyro.references.nuts import (
    NUTS_DEFAULTS,
    quadrature_posterior,
    run_nuts_per_row,
    run_nuts_per_row_pyro,
    select_rows,
)


def _w1(samples: np.ndarray, model, sub: TireData) -> np.ndarray:
    exact = quadrature_posterior(model, sub)
    return D.wasserstein1_samples_grid(samples.reshape(-1, len(sub)), exact.grid,
                                       exact.density) / exact.sd


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", type=Path, default=Path("runs/bench/run"))
    ap.add_argument("--points", type=int, default=200)
    ap.add_argument("--pyro-points", type=int, default=10)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    set_threads(1)
    if not (args.run / "manifest.json").exists():
        data = args.run.parent / "data"
        rfe(["simulate", "--out", str(data), "--scale", "small", "--quiet", "--no-figures"])
        rfe(["train", str(data), "--out", str(args.run), "--steps", "3000", "--quiet"])
    run = load_run(args.run)
    model = run.model.eval()
    test = TireData.from_frame(run_data(run, None, require_mu=False).test,
                               tuple(run.config["model"]["observe"]))
    sub = test.subset(select_rows(test, args.points))
    few = sub.subset(np.arange(min(args.pyro_points, len(sub))))
    rows = []
    for name, fn, kind, data in (
            ("NUTS per row, batched", run_nuts_per_row, "per-row", sub),
            ("NUTS per row, Pyro", run_nuts_per_row_pyro, "per-row-pyro", few)):
        chains, draws = NUTS_DEFAULTS[kind]
        res = fn(model, data, chains=chains, draws=draws, workers=args.workers)
        w1 = _w1(res.samples, model, data)
        rows.append((f"{name} ({chains} x {draws})", len(data), res.seconds / len(data),
                     float(w1.max()), float(np.median(w1))))
    with torch.no_grad():
        run.guide.posterior(sub.inputs, sub.obs)  # warm-up
        reps = 50
        t0 = time.perf_counter()
        for _ in range(reps):
            q = run.guide.posterior(sub.inputs, sub.obs)
            q.mean, q.stddev  # noqa: B018 - the read-out is part of the answer
        vi = (time.perf_counter() - t0) / reps / len(sub)
    print(f"run {args.run}; torch {torch.__version__}; {args.workers} worker processes, one "
          f"thread each; warm-up 300 per chain")
    print("| sampler | rows | s per row | W1 / sd max | W1 / sd median |")
    print("|---|---|---|---|---|")
    for name, n, spr, wmax, wmed in rows:
        print(f"| {name} | {n} | {spr:.3g} | {wmax:.3f} | {wmed:.3f} |")
    print(f"| amortized guide (one forward pass) | {len(sub)} | {vi:.2g} | | |")
    print(f"batched over Pyro, seconds per row: {rows[1][2] / rows[0][2]:.0f} times faster")


if __name__ == "__main__":
    main()
