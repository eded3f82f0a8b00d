"""Paper-scale simulation time: rows, runs and seconds (target <= 60 s on 2 cores).

Run: .venv/bin/python benchmarks/bench_simulate.py [--scale paper|small] [--seed N]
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
    args = ap.parse_args()
    t0 = time.perf_counter()
    train, test, meta = simulate_dataset(SimConfig(seed=args.seed, scale=args.scale),
                                         progress=False)
    dt = time.perf_counter() - t0
    runs = len(meta["runs"])
    rows = len(train) + len(test)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}")
    print(f"{'scale':>6} {'runs':>5} {'rows':>9} {'seconds':>8} {'rows/s':>9}")
    print(f"{args.scale:>6} {runs:>5} {rows:>9,} {dt:8.1f} {rows / dt:9,.0f}")


if __name__ == "__main__":
    main()
