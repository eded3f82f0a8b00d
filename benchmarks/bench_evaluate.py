"""Seconds and peak memory of `rfe evaluate` (oracle included) for 5k, 30k and 100k rows.

Run: .venv/bin/python benchmarks/bench_evaluate.py [--rows 5000 30000 100000]
A small run is trained on the small dataset and scored on the paper-scale dataset (so that
100k rows exist per split); both are made first if missing (not timed). Each evaluation is
a fresh process; its peak resident memory comes from the kernel (wait4).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

RFE = [sys.executable, "-m", "rfe_pyro.cli"]


def _ensure(root: Path) -> tuple[Path, Path]:
    small, paper, run = root / "small", root / "paper", root / "run"
    for out, scale in ((small, "small"), (paper, "paper")):
        if not (out / "manifest.json").exists():
            subprocess.run([*RFE, "simulate", "--out", str(out), "--scale", scale, "--quiet",
                            "--no-figures"], check=True)
    if not (run / "manifest.json").exists():
        subprocess.run([*RFE, "train", str(small), "--out", str(run), "--steps", "1500",
                        "--quiet"], check=True)
    return paper, run


def _timed(cmd: list[str]) -> tuple[float, float]:
    """(wall seconds, peak RSS in GB) of one child process."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL)
    _, status, usage = os.wait4(proc.pid, 0)
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"failed: {' '.join(cmd)}")
    return time.perf_counter() - t0, usage.ru_maxrss / 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--rows", type=int, nargs="+", default=[5000, 30000, 100000])
    ap.add_argument("--root", type=Path, default=Path("runs/bench_evaluate"))
    args = ap.parse_args()
    paper, run = _ensure(args.root)
    print(f"{'rows per split':>15} {'seconds':>8} {'peak GB':>8}")
    for n in args.rows:
        out = args.root / f"eval_{n}"
        sec, gb = _timed([*RFE, "evaluate", str(run), "--data", str(paper), "--max-rows",
                          str(n), "--out", str(out), "--force", "--quiet"])
        print(f"{n:>15,} {sec:>8.1f} {gb:>8.2f}")
    print(f"(train and test split each; {os.cpu_count()} cores; torch threads 2)")


if __name__ == "__main__":
    main()
