"""Magic Formula 6.1 evaluations per second for 1e6 points, float64 and float32, side by side.

Run: .venv/bin/python benchmarks/bench_magic_formula.py [--points N] [--repeats R]
"""

from __future__ import annotations

import argparse
import time

import torch

from rfe_pyro.physics.magic_formula import magic_formula
from rfe_pyro.physics.tir import default_tire_path, read_tir


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--chunk", type=int, default=0, help="evaluate in chunks of this size")
    args = ap.parse_args()
    tire = read_tir(default_tire_path())
    n = args.points
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, points {n:,}")
    print(f"{'dtype':>8} {'chunk':>8} {'best s':>8} {'Mpts/s':>8}")
    for dtype in (torch.float64, torch.float32):
        g = torch.Generator().manual_seed(0)
        fz = 2000 + 8000 * torch.rand(n, generator=g, dtype=dtype)
        kappa = 0.4 * torch.rand(n, generator=g, dtype=dtype) - 0.2
        alpha = 0.4 * torch.rand(n, generator=g, dtype=dtype) - 0.2
        mu = 0.1 + 0.9 * torch.rand(n, generator=g, dtype=dtype)
        chunks = [args.chunk] if args.chunk else [0, 65536]
        for chunk in chunks:
            step = chunk or n
            with torch.no_grad():
                best = float("inf")
                for rep in range(args.repeats + 1):  # the first is a warm-up
                    t0 = time.perf_counter()
                    for i in range(0, n, step):
                        s = slice(i, i + step)
                        magic_formula(tire, fz[s], kappa[s], alpha[s], LMUX=mu[s], LMUY=mu[s])
                    if rep:
                        best = min(best, time.perf_counter() - t0)
            name = str(dtype).split(".")[-1]
            print(f"{name:>8} {step:>8} {best:8.3f} {n / best / 1e6:8.2f}")


if __name__ == "__main__":
    main()
