"""Paper-scale simulation time: rows, runs and seconds (target <= 60 s on 2 cores), with the
vehicle's sub-step as a traced graph (the default) and, with --eager too, without it, with
whether the two gave the same bytes.

Run: .venv/bin/python benchmarks/bench_simulate.py [--scale paper|small] [--seed N] [--eager]
"""

from __future__ import annotations

import argparse
import time

import torch

from rfe_pyro.simulation.dataset import SimConfig, simulate_dataset


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scale", default="paper", choices=("paper", "small"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--eager", action="store_true",
                    help="also time the sub-step without the traced graph")
    args = ap.parse_args()
    cfg = SimConfig(seed=args.seed, scale=args.scale)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}")
    print(f"{'scale':>6} {'step':>7} {'runs':>5} {'rows':>9} {'seconds':>8} {'rows/s':>9}")
    frames = {}
    for jit in (True, False) if args.eager else (True,):
        t0 = time.perf_counter()
        train, test, meta = simulate_dataset(cfg, progress=False, jit=jit)
        dt = time.perf_counter() - t0
        frames[jit] = (train, test)
        rows = len(train) + len(test)
        print(f"{args.scale:>6} {'traced' if jit else 'eager':>7} {len(meta['runs']):>5} "
              f"{rows:>9,} {dt:8.1f} {rows / dt:9,.0f}")
    if args.eager:
        same = all(a.equals(b) for a, b in zip(frames[True], frames[False], strict=True))
        print(f"the same frames, traced and eager: {same}")


if __name__ == "__main__":
    main()
