"""How much `rfe demo`'s figures move with the seed, beside the exact answer's own spread.

The demo's small scale has 7 test runs (one per held-out maneuver, each at one or two
friction levels): its rows share their run's friction and excitation, so one test split
measures coverage and log loss with an error of its own. This script runs `rfe demo` as a
user does (simulation, default training, evaluation) for several seeds and prints, per seed
and as mean (sd) [min, max], the test coverage and MSLL of the amortized estimator (VI) and of
the noisy-input oracle (the true tire's posterior; on `--mu continuous` data its prior is the
data's, so it is the exact posterior and any distance of its coverage from nominal is the
split's noise), the gap between them and the training time. A refused fit (nothing
written) is listed with its message. With ``--train-args`` each seed's demo data is trained
with other `rfe train` arguments instead of the default, so a recipe meets the same seeds
(the arguments start from `rfe train`'s default recipe, `posterior`; sections written
before it started from the paper's and reproduce with `--recipe paper` in front). A seed's
finished demo is reused: after a change of the default, give the default's arguments as
``--train-args`` (or a fresh ``--work``) to measure it anew.
Run (about a minute per seed and process on 2 cores for the default):

    .venv/bin/python benchmarks/demo_seeds.py --work runs/demo_seeds --seeds 0 1 2 3 4 5 6 7 \\
        --mu discrete continuous --results docs/results.md
    .venv/bin/python benchmarks/demo_seeds.py --work runs/demo_seeds --mu discrete --jobs 2 \\
        --train-args '--cut --guide-fit simulated --decoder hybrid:slip_noise=0.1' \\
        --results docs/results.md --section 'demo seeds, physical decoder, guide refitted'
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from _page import (  # the helper beside this script
    add_page_arguments,
    check_page,
    coverage_cell,
    slug,
    spread_cell,
    within_points,
    write_page,
)

from rfe_pyro.cli.demo import DEMO_STEPS
from rfe_pyro.inference.envelope_check import ENVELOPE_KL_LIMIT, check_envelope

RFE = [sys.executable, "-m", "rfe_pyro.cli"]
LEVELS = ("68", "95", "99")
SMALL_STEPS = DEMO_STEPS["small"]  # rfe demo's step limits at the small scale


def _run(cmd: list[str], failed: Path) -> float | None:
    """Run one command; a refusal is a result too: its exit code and stderr kept in
    ``failed``. Returns the seconds it took, or None when it failed."""
    t0 = time.perf_counter()
    p = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if p.returncode != 0:
        failed.write_text(f"exit code {p.returncode}\n{p.stderr}")
        return None
    return time.perf_counter() - t0


def demo(work: Path, mu: str, seed: int, train_args: list[str] | None = None) -> dict:
    """Run (or reuse) one seed: the default demo, or with ``train_args`` a training of the
    demo's data with those `rfe train` arguments (the demo's step limit) and its evaluation;
    return its figures."""
    base = work / f"{mu}-s{seed}"
    recipe = None if train_args is None else slug(" ".join(train_args), limit=80)
    out = base if recipe is None else work / recipe / f"{mu}-s{seed}"
    run = out / "run"
    metrics = run / "eval" / "metrics.json"
    failed = out.parent / f"{out.name}.failed"
    if not metrics.is_file() and not failed.is_file():
        if train_args is None:
            wall = _run([*RFE, "demo", "--out", str(out), "--seed", str(seed), "--mu", mu,
                         "--quiet"], failed)
        else:
            out.mkdir(parents=True, exist_ok=True)
            wall = _run([*RFE, "train", str(seed_data(work, mu, seed)), "--out", str(run),
                         "--steps", str(SMALL_STEPS[0]), "--guide-steps", str(SMALL_STEPS[1]),
                         "--seed", str(seed), "--quiet", *train_args], failed)
            if wall is not None:
                more = _run([*RFE, "evaluate", str(run), "--max-rows", "20000", "--quiet"],
                            failed)
                wall = None if more is None else wall + more
        if wall is not None:
            (out / "wall_s.txt").write_text(f"{wall:.1f}\n")
    if failed.is_file():
        text = failed.read_text().splitlines()
        lines = [ln for ln in text if ln.startswith("error:")]
        return {"mu": mu, "seed": seed, "failed": f"{text[0]}: {lines[0] if lines else '?'}"}
    m = json.loads(metrics.read_text())
    hist = json.loads((run / "history.json").read_text())
    wall_file = out / "wall_s.txt"
    return {"mu": mu, "seed": seed,
            "vi": [m["test"]["mu"]["coverage"][lv] for lv in LEVELS],
            "oracle": [m["oracle"]["mu"]["coverage"][lv] for lv in LEVELS],
            "vi_msll": m["test"]["mu"]["msll"], "oracle_msll": m["oracle"]["mu"]["msll"],
            "gap": m["gap_to_oracle"]["vi"]["msll"], "train_s": hist["seconds"],
            "converged": bool(hist["convergence"]["converged"]),
            "refit_converged": ((hist.get("guide_fit") or {}).get("convergence") or {}
                                ).get("converged"),
            "envelope": (hist.get("guide_fit") or {}).get("envelope_check"),
            "wall_s": float(wall_file.read_text()) if wall_file.is_file() else float("nan")}


def seed_data(work: Path, mu: str, seed: int) -> Path:
    """The seed's demo data: the default demo's, or, where that demo was refused (and so
    kept nothing), the same simulation (`rfe simulate` with the demo's arguments)."""
    data = work / f"{mu}-s{seed}" / "data"
    if (data / "meta.json").is_file():
        return data
    data = work / "data" / f"{mu}-s{seed}"
    if not (data / "meta.json").is_file():
        subprocess.run([*RFE, "simulate", "--out", str(data), "--scale", "small", "--seed",
                        str(seed), "--mu", mu, "--quiet"], check=True, stdout=subprocess.DEVNULL)
    return data


def table(rows: list[dict], mu: str) -> list[str]:
    rs = [r for r in rows if r["mu"] == mu and "failed" not in r]
    bad = [r for r in rows if r["mu"] == mu and "failed" in r]
    seeds = sorted(r["seed"] for r in rs + bad)
    lines = [f"### `--mu {mu}`, seeds {', '.join(map(str, seeds))}", "",
             "| seed | VI coverage 68 / 95 / 99 | oracle coverage 68 / 95 / 99 | VI MSLL | "
             "oracle MSLL | gap | converged: fit / refit | envelope KL | train s | demo s |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rs:
        env = "-" if not r.get("envelope") else f"{r['envelope']['envelope_kl_mean']:.3f}"
        lines.append(f"| {r['seed']} | {coverage_cell(r['vi'])} | {coverage_cell(r['oracle'])} | "
                     f"{r['vi_msll']:.3f} | {r['oracle_msll']:.3f} | {r['gap']:.3f} | "
                     f"{_yes(r['converged'])} / {_yes(r['refit_converged'])} | {env} | "
                     f"{r['train_s']:.0f} | "
                     f"{r['wall_s']:.0f} |")
    lines += ["", "| over the seeds: mean (sd) [min, max] | 68 % | 95 % | 99 % |",
              "|---|---|---|---|"]
    for who in ("vi", "oracle"):
        c = np.array([r[who] for r in rs]) * 100
        lines.append(f"| {'VI' if who == 'vi' else 'oracle'} coverage | "
                     + " | ".join(spread_cell(c[:, j], ".1f") for j in range(3)) + " |")
        within = np.mean(within_points(c)) * 100
        lines.append(f"| {'VI' if who == 'vi' else 'oracle'}: share of seeds within 4 points "
                     f"at every level | {within:.0f} % | | |")
    g = np.array([r["gap"] for r in rs])
    lines.append(f"| VI gap to the oracle, nats | {spread_cell(g, '.3f')} | share ≤ 0.3: "
                 f"{np.mean(g <= 0.3) * 100:.0f} % | |")
    lines += _envelope_lines(rs)
    if bad:
        lines += ["", f"Refused (nothing written; not in the figures above), "
                  f"{len(bad)} of {len(bad) + len(rs)} seeds:", ""]
        lines += [f"- seed {r['seed']}: `{r['failed']}`" for r in bad]
    return lines


def _yes(converged: bool | None) -> str:
    """A convergence report's verdict; '-' where the run has none (no refit, or older)."""
    return "-" if converged is None else "yes" if converged else "no"


def _envelope_lines(rs: list[dict]) -> list[str]:
    """How the envelope check (no test rows) foretold the test coverage: seeds within 4
    points at every level among those it passed and those it flagged."""
    checked = [r for r in rs if r.get("envelope")]
    if not checked:
        return []
    ok = np.array([check_envelope(r["envelope"])[0] for r in checked])
    within = within_points(np.array([r["vi"] for r in checked]) * 100)
    return ["", f"The envelope check (`rfe train`'s, on draws from the trained model over the "
            f"envelope of the training and held-out rows' states, no test rows; flagged above "
            f"{ENVELOPE_KL_LIMIT:g} nats): passed {ok.sum()} of {len(checked)} seeds, "
            f"{(ok & within).sum()} of them within 4 points at every level; flagged "
            f"{(~ok).sum()}, {(~ok & within).sum()} of them within 4 points."]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True,
                    help="a folder for the demos (created; existing demos in it are reused)")
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(8)))
    ap.add_argument("--mu", nargs="+", choices=("discrete", "continuous"),
                    default=["discrete"])
    ap.add_argument("--jobs", type=int, default=1, help="demos at once (one per core)")
    ap.add_argument("--train-args", default=None,
                    help="instead of the default, train each seed's demo data with these "
                         "`rfe train` arguments (one string, e.g. '--cut --guide-fit "
                         "simulated'); the demo's step limit unless they give --steps")
    add_page_arguments(ap, "demo seeds")
    args = ap.parse_args()
    check_page(args)
    if args.jobs < 1:
        ap.error("--jobs: at least 1")
    args.work.mkdir(parents=True, exist_ok=True)
    train_args = None if args.train_args is None else shlex.split(args.train_args)
    jobs = [(mu, s) for mu in args.mu for s in sorted(args.seeds)]
    if train_args is not None:  # the seeds' data first, so that two jobs never make one
        for mu, s in jobs:
            seed_data(args.work, mu, s)
    with ThreadPoolExecutor(args.jobs) as pool:
        rows = list(pool.map(lambda j: demo(args.work, *j, train_args), jobs))
    lines: list[str] = []
    for mu in args.mu:
        lines += [*table(rows, mu), ""]
    print("\n".join(lines))
    what = ("trains the default" if train_args is None else
            f"is trained with `rfe train DATA --steps {SMALL_STEPS[0]} --guide-steps "
            f"{SMALL_STEPS[1]} --seed SEED "
            f"{shlex.join(train_args)}`")
    write_page(args, "How `rfe demo`'s figures move with the seed",
               f" with {args.jobs} job(s) at once on this machine. Each seed simulates its own "
               f"small-scale data (the demo's) and {what}; the oracle is the true tire's "
               "posterior under the data's prior range (the exact posterior on continuous "
               "data), scored on the same test rows.", lines[:-1])


if __name__ == "__main__":
    main()
