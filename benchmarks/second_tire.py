"""rfe train's default recipe on a second tire at small scale: does what was tuned on the
shipped tire carry over? Its hybrid decoder starts from the dataset's own tire file, as a
user's would from theirs (`--tire`).

Run: .venv/bin/python benchmarks/second_tire.py [--tire MY.tir] [--seeds 0 1]
        [--data-seeds 0 1 2 3 4] [--datasets second] [--work runs/second_tire]
        [--results docs/results.md --section "second tire"]

Without --tire it writes a variant of the shipped MF 6.1 tire (the project has one measured
tire file): a softer, rounder, more load-sensitive tire, each change named in VARIANT below,
so that slip stiffness, peak shape and load dependence all differ from what the defaults
were chosen on. It simulates the small dataset (the demo's maneuvers, discrete friction,
seed 0) once with the shipped tire and once with the second on front and rear axles, then
trains and scores the configurations on both with benchmarks/study.py (each oracle uses its
dataset's own tire, copied into the dataset).

A small dataset has 7 test runs, whose rows share their run's friction and excitation, so
one test split's coverage has an error of its own (the oracle's own coverage moves by
several points between splits). ``--data-seeds`` simulates each tire's dataset once per
seed (seed 0 is the folder ``second``, seed s > 0 ``second-d{s}``) and adds a table over
the datasets: per run, the coverage of the amortized estimator (VI) with its spread over
the test runs (a bootstrap of the runs, from `rfe evaluate`), beside the noisy-input
oracle's on the same rows, and how many runs are within 4 points of nominal at every level.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from _page import (  # the helper beside this script
    NOMINAL,
    add_page_arguments,
    check_page,
    coverage_cell,
    slug,
    spread_cell,
    within_points,
    write_page,
)

from rfe_pyro.physics.tir import default_tire_path, read_tir

#: parameter -> value in the variant (the shipped tire's value in the comment)
VARIANT = {
    "PKX1": 22.0,      # 32.91: longitudinal slip stiffness Kx/Fz, 33 % softer
    "PKY1": -19.0,     # -28.32: cornering stiffness Ky/Fznom, 33 % softer
    "PCX1": 1.35,      # 1.548: a rounder longitudinal peak
    "PCY1": 1.30,      # 1.476: a rounder lateral peak
    "PDX2": -0.18,     # -0.112: friction falls faster with load
    "PDY2": -0.20,     # -0.132
    "PEX1": -0.30,     # 0.27: curvature, a sharper fall after the peak
    "PEY1": -0.80,     # -0.347
}

RFE = [sys.executable, "-m", "rfe_pyro.cli"]
HERE = Path(__file__).parent


def write_variant(out: Path) -> Path:
    """Write the shipped tire with VARIANT's values; checked by reading it back."""
    text = default_tire_path().read_text()
    for name, value in VARIANT.items():
        text, n = re.subn(rf"^({name}\s*=\s*)\S+", rf"\g<1>{value}", text, flags=re.M)
        if n != 1:
            raise RuntimeError(f"{name}: found {n} times in the shipped tire")
    if out.is_file():  # written by an earlier call; never replace someone else's file
        if out.read_text() != text:
            raise SystemExit(f"{out}: exists and is not this script's variant; give --tire "
                             "or another --work")
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text(text)
    read_tir(tmp)  # refuse a file the reader would not take
    tmp.replace(out)
    return out


def dataset_name(tire: str, seed: int) -> str:
    """The folder of ``tire``'s dataset simulated with ``seed`` (seed 0 keeps the name that
    the runs before ``--data-seeds`` used)."""
    return tire if seed == 0 else f"{tire}-d{seed}"


def _coverage(metrics: dict, who: str) -> list[float]:
    return [metrics[who]["mu"]["coverage"][str(lv)] for lv in NOMINAL]


def _spread68(metrics: dict) -> str:
    sp = metrics["test"]["mu"].get("coverage_spread")
    return "-" if sp is None else f"{sp['68']['sd']:.1f}"


def datasets_table(runs: list[tuple[str, str, int, int, Path]]) -> list[str]:
    """The table over the datasets: one row per (tire, dataset, data seed, training seed,
    run), then each tire's runs summed up."""
    lines = ["| dataset | data seed | training seed | test runs | VI coverage 68 / 95 / 99 | "
             "VI 68 % sd over the test runs | oracle coverage 68 / 95 / 99 | MSLL gap to "
             "the oracle |", "|---|---|---|---|---|---|---|---|"]
    rows = []
    for tire, name, data_seed, seed, run in runs:
        m = json.loads((run / "eval" / "metrics.json").read_text())
        vi, oracle = _coverage(m, "test"), _coverage(m, "oracle")
        sp = m["test"]["mu"].get("coverage_spread")
        rows.append((tire, vi, oracle))
        lines.append(f"| {name} | {data_seed} | {seed} | {sp['runs'] if sp else '-'} | "
                     f"{coverage_cell(vi)} | {_spread68(m)} | {coverage_cell(oracle)} | "
                     f"{m['gap_to_oracle']['vi']['msll']:.3f} |")
    for tire in sorted({r[0] for r in rows}):
        mine = [r for r in rows if r[0] == tire]
        lines += ["", f"| {tire}, over {len(mine)} runs: mean (sd) [min, max] | 68 % | 95 % | "
                  "99 % | within 4 points at every level |", "|---|---|---|---|---|"]
        for who, col in (("VI", 1), ("oracle", 2)):
            c = np.array([r[col] for r in mine]) * 100
            lines.append(f"| {who} coverage | "
                         + " | ".join(spread_cell(c[:, j], ".1f") for j in range(3))
                         + f" | {int(within_points(c).sum())} of {len(mine)} |")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tire", type=Path, help="a .tir file (default: the variant)")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    ap.add_argument("--data-seeds", nargs="+", type=int, default=[0],
                    help="simulate each tire's dataset with each of these seeds")
    ap.add_argument("--datasets", nargs="+", choices=("shipped", "second"),
                    default=["shipped", "second"], help="which tires' datasets")
    ap.add_argument("--work", type=Path, default=Path("runs/second_tire"))
    ap.add_argument("--configs", nargs="+", default=["the posterior recipe, the data's own "
                                                     "tire file"])
    add_page_arguments(ap, "second tire")
    args = ap.parse_args()
    check_page(args)
    tire = args.tire or write_variant(args.work / "variant.tir")
    tires = {"shipped": default_tire_path(), "second": tire}
    datasets = [(t, args.work / dataset_name(t, d), d) for t in args.datasets
                for d in args.data_seeds]
    for t, data, d in datasets:
        if not (data / "meta.json").is_file():
            subprocess.run([*RFE, "simulate", "--out", str(data), "--scale", "small",
                            "--tire", str(tires[t]), "--seed", str(d), "--no-figures",
                            "--quiet"], check=True)
    with tempfile.TemporaryDirectory() as tmp:
        tables = Path(tmp) / "study.md"
        subprocess.run([sys.executable, str(HERE / "study.py"),
                        "--data", *(str(data) for _, data, _ in datasets), "--work",
                        str(args.work / "runs"), "--seeds", *map(str, args.seeds),
                        "--configs", *args.configs, "--out", str(tables)], check=True)
        lines = tables.read_text().splitlines()[4:]  # study.py's tables, without its heading
    if len(args.data_seeds) > 1:
        for config in args.configs:
            runs = [(t, data.name, d, s,
                     args.work / "runs" / data.name / f"{slug(config)}-s{s}")
                    for t, data, d in datasets for s in args.seeds]
            lines += ["", f"### {config}, over the datasets", "", *datasets_table(runs)]
    print("\n".join(lines))
    write_page(args, "Ablation study, small scale: a second tire", "; see "
               "benchmarks/study.py's docstring for the columns and this script's for the "
               "table over the datasets.", [line.replace("## ", "### ", 1)
                                            if line.startswith("## ") else line
                                            for line in lines])

if __name__ == "__main__":
    main()
