"""Seconds to read and check a CSV log, whole (`load_table`, as `rfe train` and
`rfe evaluate` read data) and chunk by chunk (`iter_log_chunks`, as `rfe estimate` reads a
log), in three layouts and each compression a CSV is read in.

Run: .venv/bin/python benchmarks/read_logs.py [--rows 1000000] [--repeats 2] [--campaign K]
Each log is the same rows (forces of a linear tire, so that the units check passes) written
as pandas writes them: UTF-8 with commas; cp1252 with semicolons and decimal commas; UTF-16
with tabs; each plain, .gz, .bz2, .xz and a .zip of one CSV. Prints the best of the repeats
per case, with the file's size. With ``--campaign K`` it reads instead the same rows as a
training read does (``load_training``): one file, a campaign of K logs a row per wheel, and
the same K logs with a column per wheel (``--wheel-columns``).
"""

from __future__ import annotations

import argparse
import bz2
import gzip
import lzma
import tempfile
import time
import zipfile
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from rfe_pyro.data.campaign import load_training
from rfe_pyro.data.io import load_table
from rfe_pyro.data.logs import iter_log_chunks

REQUIRE = ("kappa", "alpha", "Fz", "Fx", "Fy")
LAYOUTS = {"utf-8, comma": dict(sep=",", decimal=".", encoding="utf-8"),
           "cp1252, semicolon, decimal comma": dict(sep=";", decimal=",", encoding="cp1252"),
           "utf-16, tab": dict(sep="\t", decimal=".", encoding="utf-16")}
PACKERS = {".gz": gzip.open, ".bz2": bz2.open, ".xz": lzma.open}


def _rows(n: int) -> pd.DataFrame:
    rng = np.random.default_rng(0)
    fz = rng.uniform(3000, 5000, n)
    kappa, alpha = rng.normal(0, 0.05, n), rng.normal(0, 0.05, n)
    return pd.DataFrame({"t": np.arange(n) * 0.01, "kappa": kappa, "alpha": alpha, "Fz": fz,
                         "Fx": 15 * fz * kappa.clip(-0.03, 0.03),
                         "Fy": -15 * fz * alpha.clip(-0.03, 0.03), "run_id": 0,
                         "wheel": "FL"})


def _write(df: pd.DataFrame, folder: Path, name: str, layout: dict) -> list[Path]:
    plain = folder / f"{name}.csv"
    df.to_csv(plain, index=False, **layout)
    data = plain.read_bytes()
    paths = [plain]
    for suffix, opener in PACKERS.items():
        path = folder / f"{name}.csv{suffix}"
        with opener(path, "wb") as f:
            f.write(data)
        paths.append(path)
    path = folder / f"{name}.zip"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr(f"{name}.csv", data)
    return [*paths, path]


def _best(read, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        read()
        times.append(time.perf_counter() - start)
    return min(times)


def _campaign(df: pd.DataFrame, logs: int, repeats: int) -> None:
    """One file against ``logs`` logs of its rows, a row per wheel and a column per wheel."""
    from rfe_pyro.data.wide import WheelColumns

    wheels = ("FL", "FR", "RL", "RR")
    instants = len(df) // len(wheels)  # an instant's wheels in one log
    df = df.iloc[: instants * len(wheels)].assign(
        wheel=np.tile(wheels, instants), t=np.repeat(np.arange(instants) * 0.01, len(wheels)),
        run_id=np.repeat(np.arange(instants) * logs // instants, len(wheels)))
    print(f"{len(df):,} rows; best of {repeats}; seconds to read as rfe train does")
    with tempfile.TemporaryDirectory() as tmp:
        one, long, wide = Path(tmp) / "one.csv", Path(tmp) / "long", Path(tmp) / "wide"
        df.to_csv(one, index=False)
        long.mkdir()
        wide.mkdir()
        for rid, rows in df.groupby("run_id"):
            rows = rows.drop(columns="run_id")
            rows.to_csv(long / f"log{rid:04d}.csv", index=False)
            w = rows.pivot(index="t", columns="wheel", values=list(REQUIRE))
            w.columns = [f"{q}_{k}" for q, k in w.columns]
            w.reset_index().to_csv(wide / f"log{rid:04d}.csv", index=False)
        layout = WheelColumns("{name}_{wheel}", wheels)
        for label, src, wc in (("one file", one, None), (f"{logs} logs", long, None),
                               (f"{logs} logs, a column per wheel", wide, layout)):
            secs = _best(lambda s=src, w=wc: load_training(s, None, REQUIRE, wheel_columns=w),
                         repeats)
            size = sum(f.stat().st_size for f in ([src] if src.is_file() else src.iterdir()))
            print(f"{label:34s} {size / 1e6:6.1f} MB {secs:6.2f} s", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=1_000_000)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--campaign", type=int, metavar="K",
                        help="read the rows as a campaign of K logs instead")
    args = parser.parse_args()
    torch.set_num_threads(1)
    df = _rows(args.rows)
    if args.campaign:
        _campaign(df, args.campaign, args.repeats)
        return
    print(f"{args.rows:,} rows; best of {args.repeats}; seconds whole / in chunks of 100,000")
    print(f"{'layout':34s} {'file':10s} {'MB':>6s} {'whole':>6s} {'chunks':>6s}")
    with tempfile.TemporaryDirectory() as tmp:
        for n, (label, layout) in enumerate(LAYOUTS.items()):
            for path in _write(df, Path(tmp), f"log{n}", layout):
                whole = _best(lambda p=path: load_table(p, require=REQUIRE), args.repeats)
                chunks = _best(lambda p=path: sum(len(c.rows) for c in
                                                  iter_log_chunks(p, 100_000, REQUIRE)),
                               args.repeats)
                kind = path.suffix if path.suffix != ".csv" else "plain"
                print(f"{label:34s} {kind:10s} {path.stat().st_size / 1e6:6.1f} "
                      f"{whole:6.2f} {chunks:6.2f}", flush=True)


if __name__ == "__main__":
    main()
