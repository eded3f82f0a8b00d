"""Fused intervals on held-out roads: the filter's settings fitted on each run's validation
runs (``rfe fusion-fit``), then scored on the test maneuvers it never saw, beside the
per-sample posterior, the filter's built-in defaults and its previous defaults.

For each run: the grid of settings is scored once on the run's validation runs; the setting
each rule (covering, best log score) picks there is then run on every test row, grouped per
run and wheel as ``rfe estimate`` does. Figures: the fused posterior's mean log density at
the true mu, coverage of its central 50 % and 90 % intervals, MAE of its mean, and after
each friction change of the test runs, how often and how fast the fused mean comes within
0.05 of the new level. Run (about five minutes a run on one core):

    .venv/bin/python benchmarks/fusion_fit.py runs/study/cont/normal-guide--default-s0 \
        runs/study/cont/normal-guide--default-s1 --results docs/results.md
"""

from __future__ import annotations

import argparse
import math
import shlex
import sys
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch
from _page import add_page_arguments, check_page

from rfe_pyro import load_run
from rfe_pyro.data.validation import write_section
from rfe_pyro.evaluation.workflow import run_data
from rfe_pyro.inference.estimate import log_prior_on
from rfe_pyro.inference.fusion import BLOCK, FusionConfig, fuse
from rfe_pyro.inference.fusion_fit import (
    choose_setting,
    log_sequences,
    run_fusion_fit,
    score_fusion,
    setting,
    validation_log,
)

#: the filter's built-in settings before they were chosen on validation runs (chosen by hand
#: on the small dataset's training log), kept as a row to compare with
#: (drift 0.05 and hazard 0.2 in the filter before stop 56, which processed one sample's step
#: per block: the same settings in its units now)
PREVIOUS = FusionConfig(temper=0.1, drift=0.05 / math.sqrt(BLOCK), hazard=0.2 / BLOCK,
                        floor=0.0)


def change_response(seqs, log_prior: np.ndarray, cfg: FusionConfig) -> dict:
    """After each friction change in the test sequences (mu moves by more than 0.01 between
    rows): whether the fused mean comes within 0.05 of the new level before the next
    change, and how long it takes (s)."""
    reached, times = 0, []
    changes = 0
    for q in seqs:
        mean = fuse(q.log_lik, q.t, log_prior, cfg, sources=q.sources)[0]["mean"]
        at = np.flatnonzero(np.abs(np.diff(q.mu)) > 0.01) + 1
        ends = np.append(at[1:], len(q.mu)) if at.size else at
        for a, b in zip(at, ends, strict=True):
            changes += 1
            near = np.flatnonzero(np.abs(mean[a:b] - q.mu[a:b]) < 0.05)
            if near.size:
                reached += 1
                times.append(q.t[a + near[0]] - q.t[a])
    return {"changes": changes, "reached": reached / max(changes, 1),
            "median_s": float(np.median(times)) if times else float("nan"),
            "p90_s": float(np.percentile(times, 90)) if times else float("nan")}


def _setting(c: FusionConfig) -> str:
    return f"temper {c.temper:g}, drift {c.drift:g}, hazard {c.hazard:g}, floor {c.floor:g}"


def measure(path: Path) -> list[dict]:
    """Rows of the table for one run: per sample, the defaults, each rule's choice."""
    run = load_run(path)
    rd = run_data(run)
    observe = tuple(run.config["model"]["observe"])
    base = FusionConfig()
    grid = base.points()
    lp = log_prior_on(run.model, grid)
    val_seqs, val_per = log_sequences(run.model, run.guide,
                                      validation_log(rd.train, run.config["train"]),
                                      observe, grid, sort=True)  # as rfe fusion-fit
    test_seqs, test_per = log_sequences(run.model, run.guide, rd.test, observe, grid)
    rows = [{"method": "per sample", "val": val_per, "test": test_per}]
    scores = run_fusion_fit(val_seqs, lp, base=base, per_sample=val_per).scores
    rules = [("covering", 0.0), ("covering", 1.0), ("log_score", 0.0)]
    settings = [("previous defaults", PREVIOUS, None), ("built-in defaults", base, None)] + [
        (f"fitted, rule {rule}" + (f", margin {margin:g}" if margin else ""),
         setting(base, best), best)
        for rule, margin in rules
        for best in [choose_setting(scores, rule, margin, len(val_seqs))[0]]]
    for name, cfg, val in settings:
        if val is None:
            val = score_fusion(val_seqs, lp, replace(cfg, floor=0.0), (cfg.floor,))[0]
        test = score_fusion(test_seqs, lp, replace(cfg, floor=0.0), (cfg.floor,))[0]
        rows.append({"method": f"fused, {name} ({_setting(cfg)})", "val": asdict(val),
                     "test": asdict(test), "change": change_response(test_seqs, lp, cfg)})
    return rows


def _cells(d: dict) -> str:
    ls = f"{d['log_score']:.3f}" if "log_score" in d else "-"
    c50 = f"{100 * d['coverage_50']:.1f}" if "coverage_50" in d else "-"
    return f"{ls} | {c50} / {100 * d['coverage_90']:.1f} | {d['mae']:.4f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    add_page_arguments(ap, "fusion")
    args = ap.parse_args()
    check_page(args)
    torch.set_num_threads(1)
    lines = ["## Fusion over time: settings fitted on validation runs, scored on test", "",
             "Written by `python benchmarks/fusion_fit.py " + shlex.join(sys.argv[1:]) + "`. "
             "Log score: mean log density of the fused posterior at the true mu (higher is "
             "better); coverage of the central 50 % and 90 % intervals in % (nominal 50 / 90); "
             "MAE of the mean. Validation: the run's held-out validation runs (the fit's "
             "rows); test: every test row (held-out maneuvers).", ""]

    def say(text: str) -> None:
        print(text, flush=True)
        lines.append(text)

    test90: dict[str, list[float]] = {}
    for path in args.runs:
        say(f"\n### {path.name}\n")
        say("| method | val log score | val coverage 50 / 90 | val MAE | test log score | "
            "test coverage 50 / 90 | test MAE | test changes reached / median s / 90th s |")
        say("|---|---|---|---|---|---|---|---|")
        for r in measure(path):
            c = r.get("change")
            ch = (f"{100 * c['reached']:.0f} % of {c['changes']} / {c['median_s']:.2f} / "
                  f"{c['p90_s']:.2f}" if c else "-")
            say(f"| {r['method']} | {_cells(r['val'])} | {_cells(r['test'])} | {ch} |")
            key = r["method"].split(" (")[0]
            test90.setdefault(key, []).append(100 * r["test"]["coverage_90"])
    say("\n### Test 90 % coverage over the runs (mean, spread)\n")
    say("| method | mean | min | max |")
    say("|---|---|---|---|")
    for k, v in test90.items():
        say(f"| {k} | {np.mean(v):.1f} | {min(v):.1f} | {max(v):.1f} |")
    if args.results is not None:
        write_section(args.results, args.section, "\n".join(lines))
        print(f"wrote the {args.section} section of {args.results}")


if __name__ == "__main__":
    main()
