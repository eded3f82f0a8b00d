"""What training rows without a friction label add: `rfe train` on a table where part of the
runs have no `mu`, beside the same table with every label and with those runs left out.

A vehicle's logs rarely all have a measured friction: a friction trailer or a known test
surface gives it on some drives, the others have none. `rfe train` reads a row without
`mu` as an unlabelled row (the paper's unlabelled part: its ELBO only, no informative
prior). Per seed this script simulates the demo's small-scale data, takes a random share of
its training runs (``--share``) and trains the demo's budget three ways on the same seed:

- **all labelled**: the table as simulated;
- **partly labelled**: those runs' `mu` blanked (NaN), so they are unlabelled rows;
- **labelled runs only**: those runs left out.

Each run is scored by `rfe evaluate` on the same test split (the held-out maneuvers, never
trained on), with the noisy-input oracle on the same rows. Run (about 3 minutes per
training and process on 2 cores):

    .venv/bin/python benchmarks/partly_labelled.py --work runs/partly --seeds 0 1 --jobs 2 \\
        --results docs/results.md
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pandas as pd
from _page import add_page_arguments, check_page, coverage_cell, spread_cell, write_page

from rfe_pyro.cli.demo import DEMO_GUIDE_START, DEMO_STEPS

RFE = [sys.executable, "-m", "rfe_pyro.cli"]
LEVELS = ("68", "95", "99")
VARIANTS = ("all labelled", "partly labelled", "labelled runs only")


def simulate(work: Path, seed: int) -> Path:
    data = work / f"s{seed}" / "data"
    if not (data / "meta.json").is_file():
        subprocess.run([*RFE, "simulate", "--out", str(data), "--scale", "small", "--seed",
                        str(seed), "--no-figures", "--quiet"], check=True,
                       stdout=subprocess.DEVNULL)
    return data


def variants(work: Path, seed: int, share: float) -> dict[str, Path]:
    """The seed's three training folders (the simulated test split and meta beside each)."""
    data = simulate(work, seed)
    train = pd.read_parquet(data / "train.parquet")
    runs = np.unique(train["run_id"])
    rng = np.random.default_rng(10_000 + seed)
    n = min(len(runs) - 2, round(share * len(runs)))  # two labelled runs: fit and hold out
    blank = rng.choice(runs, n, replace=False)
    out = {"all labelled": data}
    for name, frame in (("partly labelled", train.assign(
            mu=train["mu"].where(~train["run_id"].isin(blank)))),
                        ("labelled runs only", train[~train["run_id"].isin(blank)])):
        folder = work / f"s{seed}" / name.replace(" ", "-")
        if not (folder / "train.parquet").is_file():
            folder.mkdir(parents=True, exist_ok=True)
            for f in data.iterdir():
                if f.name not in ("train.parquet", "manifest.json") and f.is_file():
                    shutil.copy2(f, folder / f.name)
            frame.to_parquet(folder / "tmp.parquet", index=False)
            (folder / "tmp.parquet").rename(folder / "train.parquet")
        out[name] = folder
    return out


def train_and_score(folder: Path, run: Path, seed: int, train_args: list[str]) -> dict:
    """Train (or reuse) one run and score it; a refused fit (nothing written) is a result
    too: its message, kept beside the run."""
    metrics = run / "eval" / "metrics.json"
    failed = run.parent / f"{run.name}.failed"
    if not metrics.is_file() and not failed.is_file():
        t0 = time.perf_counter()
        steps, guide_steps = DEMO_STEPS["small"]
        # the demo's refit budget and start, where the recipe refits the guide
        refit = ([] if "--recipe" in train_args else
                 ["--guide-steps", str(guide_steps), "--guide-start", DEMO_GUIDE_START])
        for cmd in ([*RFE, "train", str(folder), "--out", str(run), "--steps", str(steps),
                     *refit, "--seed", str(seed), "--workers", "1", "--force", "--quiet",
                     *train_args],
                    [*RFE, "evaluate", str(run), "--max-rows", "20000", "--force",
                     "--quiet"]):
            p = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                               text=True)
            if p.returncode != 0:
                failed.write_text(f"exit code {p.returncode}\n{p.stderr}")
                break
        else:
            (run / "wall_s.txt").write_text(f"{time.perf_counter() - t0:.1f}\n")
    if failed.is_file():
        lines = [ln for ln in failed.read_text().splitlines() if ln.startswith("error:")]
        return {"failed": lines[0] if lines else failed.read_text().splitlines()[0]}
    m = json.loads(metrics.read_text())
    cfg = json.loads((run / "config.json").read_text())["data"]
    mu = m["test"]["mu"]
    return {"rows": cfg["rows"], "unlabelled": cfg.get("rows_without_mu", 0),
            "coverage": [mu["coverage"][lv] for lv in LEVELS], "msll": mu["msll"],
            "gap": m["gap_to_oracle"]["vi"]["msll"], "mae": mu["mae"], "crps": mu["crps"],
            "oracle_mae": m["oracle"]["mu"]["mae"],
            "wall_s": float((run / "wall_s.txt").read_text())}


def table(results: dict[tuple[int, str], dict], seeds: list[int]) -> list[str]:
    lines = ["| training table | seed | rows (without mu) | coverage 68 / 95 / 99 | MSLL | "
             "gap to oracle | MAE (oracle) | CRPS | train + evaluate s |",
             "|---|---|---|---|---|---|---|---|---|"]
    for v in VARIANTS:
        for s in seeds:
            r = results[s, v]
            if "failed" in r:
                lines.append(f"| {v} | {s} | refused: `{r['failed']}` | | | | | | |")
                continue
            lines.append(f"| {v} | {s} | {r['rows']:,} ({r['unlabelled']:,}) | "
                         f"{coverage_cell(r['coverage'])} | {r['msll']:.3f} | {r['gap']:.3f} | "
                         f"{r['mae']:.3f} ({r['oracle_mae']:.3f}) | {r['crps']:.4f} | "
                         f"{r['wall_s']:.0f} |")
    lines += ["", "| over the seeds: mean (sd) [min, max] | gap to oracle | MAE | CRPS | "
              "coverage at 95 % |", "|---|---|---|---|---|"]
    for v in VARIANTS:
        rs = [results[s, v] for s in seeds if "failed" not in results[s, v]]
        if not rs:
            lines.append(f"| {v} | every seed refused | | | |")
            continue
        cells = [spread_cell(np.array([r[k] for r in rs]), ".3f") for k in ("gap", "mae")]
        cells.append(spread_cell(np.array([r["crps"] for r in rs]), ".4f"))
        cells.append(spread_cell(np.array([100 * r["coverage"][1] for r in rs]), ".1f"))
        refused = sum("failed" in results[s, v] for s in seeds)
        lines.append(f"| {v}{f' ({refused} of {len(seeds)} seeds refused)' if refused else ''}"
                     " | " + " | ".join(cells) + " |")
    return lines + _paired(results, seeds)


def _paired(results: dict[tuple[int, str], dict], seeds: list[int]) -> list[str]:
    """Partly labelled against each other table, seed by seed (the seeds' spread is mostly
    the data's, which the three tables of a seed share): the mean difference and on how
    many seeds partly labelled is better (lower gap, MAE and CRPS; coverage at 95 % nearer
    nominal)."""
    lines = ["", "| partly labelled minus, paired by seed: mean (sd) [min, max]; seeds "
             "better | gap to oracle | MAE | CRPS | distance of coverage at 95 % from "
             "nominal, points |", "|---|---|---|---|---|"]
    for other in ("all labelled", "labelled runs only"):
        both = [(results[s, "partly labelled"], results[s, other]) for s in seeds
                if "failed" not in results[s, "partly labelled"]
                and "failed" not in results[s, other]]
        if not both:
            continue
        cells = []
        for key, fmt in (("gap", ".3f"), ("mae", ".4f"), ("crps", ".4f"), ("cov95", ".1f")):
            d = np.array([_score(a, key) - _score(b, key) for a, b in both])
            cells.append(f"{spread_cell(d, fmt)}; {int((d < 0).sum())} of {len(d)}")
        lines.append(f"| {other} | " + " | ".join(cells) + " |")
    return lines


def _score(r: dict, key: str) -> float:
    """A figure of one run where lower is better."""
    return abs(100 * r["coverage"][1] - 95) if key == "cov95" else r[key]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True,
                    help="a folder for the data and runs (created; finished runs are reused)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--share", type=float, default=0.5,
                    help="share of the training runs without mu (default 0.5)")
    ap.add_argument("--jobs", type=int, default=1, help="trainings at once (one per core)")
    ap.add_argument("--train-args", default="",
                    help="more `rfe train` arguments (one string), e.g. '--recipe paper' "
                         "(with --recipe, the demo's refit flags are not given)")
    add_page_arguments(ap, "partly labelled")
    args = ap.parse_args()
    check_page(args)
    if not 0 < args.share < 1 or args.jobs < 1:
        ap.error("--share must be in (0, 1) and --jobs at least 1")
    train_args = shlex.split(args.train_args)
    tag = "runs" if not train_args else "runs-" + "".join(
        c if c.isalnum() else "-" for c in args.train_args).strip("-")
    folders = {s: variants(args.work, s, args.share) for s in args.seeds}
    jobs = [(s, v) for s in args.seeds for v in VARIANTS]
    with ThreadPoolExecutor(args.jobs) as pool:
        done = pool.map(lambda j: train_and_score(
            folders[j[0]][j[1]], args.work / f"s{j[0]}" / tag / j[1].replace(" ", "-"),
            j[0], train_args), jobs)
        results = dict(zip(jobs, done, strict=True))
    lines = table(results, args.seeds)
    print("\n".join(lines))
    how = f"`rfe train`'s default recipe{' with ' + shlex.join(train_args) if train_args else ''}"
    write_page(args, "Training rows without a friction label",
               f" with {args.jobs} job(s) at once on this machine. Per seed, the demo's "
               f"small-scale data; {args.share:.0%} of its training runs drawn at random "
               "lose their `mu` (partly labelled: unlabelled rows) or are left out; "
               f"{how}, the demo's budget, the same seed; scored on the same test split "
               "beside the noisy-input oracle.", lines)


if __name__ == "__main__":
    main()
