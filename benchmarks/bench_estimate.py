"""Seconds and peak memory of `rfe estimate` on a long log (default 10 million rows).

Run: .venv/bin/python benchmarks/bench_estimate.py [--rows 10000000] [--formats parquet csv
csv.gz] [RUN]
The log is the run's test data tiled (each copy a new run_id, times shifted), written to
a temporary Parquet file chunk by chunk; `rfe estimate` (per-wheel fusion) runs in a fresh
process whose peak resident memory comes from the kernel (wait4), once per output format
(the output's size printed beside).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from rfe_pyro import load_run
from rfe_pyro.evaluation.workflow import run_data


def _tile(test: pd.DataFrame, rows: int, path: Path) -> None:
    test = test.drop(columns=[c for c in test.columns if c.endswith("_true")])
    writer, done, copy = None, 0, 0
    span = float(test["t"].max()) + 1.0
    while done < rows:
        part = test.iloc[: rows - done].copy()
        part["run_id"] = part["run_id"] + copy * 100_000
        part["t"] = part["t"] + copy * span
        table = pa.Table.from_pandas(part, preserve_index=False)
        writer = writer or pq.ParquetWriter(path, table.schema)
        writer.write_table(table)
        done, copy = done + len(part), copy + 1
    writer.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", nargs="?", type=Path, default=Path("runs/demo/run"))
    ap.add_argument("--rows", type=int, default=10_000_000)
    ap.add_argument("--formats", nargs="+", default=["parquet"],
                    choices=("parquet", "csv", "csv.gz", "csv.bz2", "csv.xz"),
                    help="output formats, one estimate each (default parquet)")
    args = ap.parse_args()
    test = run_data(load_run(args.run)).test
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "log.parquet"
        _tile(test, args.rows, log)
        for fmt in args.formats:
            out = Path(tmp) / f"est.{fmt}"
            t0 = time.perf_counter()
            proc = subprocess.Popen([sys.executable, "-m", "rfe_pyro.cli", "estimate",
                                     str(args.run), "--data", str(log), "--out", str(out),
                                     "--quiet"], env={**os.environ, "OMP_NUM_THREADS": "1"})
            _, status, usage = os.wait4(proc.pid, 0)
            seconds = time.perf_counter() - t0
            if status != 0:
                raise SystemExit(f"rfe estimate failed (status {status})")
            print(f"rfe estimate on {args.rows:,} rows into .{fmt}: {seconds:.0f} s "
                  f"({args.rows / seconds:,.0f} rows/s), peak memory "
                  f"{usage.ru_maxrss / 1024**2:.2f} GB, output {out.stat().st_size / 1e6:.0f} MB",
                  flush=True)  # before the next command's lines
            out.unlink()

if __name__ == "__main__":
    main()
