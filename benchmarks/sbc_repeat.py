"""How often SBC rejects: `rfe reference`'s SBC p-value over many SBC seeds, for the guide
and for its own model's exact posterior ranked on the same replicates.

One SBC (`run_model_sbc`, what the study's "SBC p" column shows) draws 1,000 replicates
(real tire states, mu from the model's prior, forces from its likelihood) and ranks each
truth among 99 draws of q; its chi-square p-value is uniform when q is the posterior. This
script repeats it over ``--seeds`` SBC seeds per run (new replicates each time) and, on the
first ``--exact-seeds`` of them, ranks the same truths among draws of the exact posterior
(quadrature, `run_exact_sbc`). Columns per run: q's median p and the share of seeds below
0.05 and 0.01; the p-value of all seeds' ranks pooled (seeds x 1,000 replicates: a test
that sees far smaller miscalibration than one SBC does); the pooled z-scores' mean and sd
((q's mean - truth) / q's sd); and the same for the exact posterior. The exact
posterior's share below 0.05 says whether the test itself over-rejects at these sizes
(about 5 % if not); q's, beside it, whether one SBC's low p on a run is that run's q or
chance. A second table splits the replicates both ranked by quintile of the truth drawn,
with q's and the exact posterior's z-scores in each (where over the prior q departs), and
gives how much of the model's prior lies beyond the training labels' range. The exact
posterior depends on the tire model alone: runs that share one (the same
model.pt) share its row, computed once.

Run:
    .venv/bin/python benchmarks/sbc_repeat.py RUN [RUN ...] --seeds 40 --exact-seeds 10 --jobs 2
"""

from __future__ import annotations

import argparse
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from _page import add_page_arguments, check_page, write_page  # the helper beside this script
from scipy import stats


def repeat(run_dir: Path, which: str, seeds: int, labels: bool) -> dict:
    """The SBC p-values of one run over SBC seeds 0..seeds-1 for ``which`` ("q": the guide,
    "exact": the model's exact posterior), with the pooled ranks' p-value and z-scores."""
    import torch

    from rfe_pyro import load_run
    from rfe_pyro.data.tensors import TireData
    from rfe_pyro.evaluation.workflow import run_data
    from rfe_pyro.references import diagnostics as D
    from rfe_pyro.references.compare import (
        ReferenceConfig,
        label_range,
        run_exact_sbc,
        run_model_sbc,
    )

    torch.set_num_threads(1)  # per-row work on tiny networks: one thread is fastest
    run = load_run(run_dir)
    run.model.eval()
    run.guide.eval()
    tables = run_data(run)
    data = TireData.from_frame(tables.test, tuple(run.config["model"]["observe"]))
    lab = label_range(tables.train["mu"].to_numpy())
    span = lab if labels else None
    res = []
    for s in range(seeds):
        config = ReferenceConfig(seed=s, sbc_range=span)
        res.append(run_model_sbc(run.model, run.guide, data, config) if which == "q"
                   else run_exact_sbc(run.model, data, config))
    p = np.array([r.chi2_pvalue for r in res])
    z = np.concatenate([r.z for r in res])
    out = {"p": p, "pooled": D.rank_chi2_pvalue(np.concatenate([r.ranks for r in res]),
                                                res[0].num_draws),
           "z_mean": float(z.mean()), "z_sd": float(z.std()), "labels": lab,
           "z_by_seed": [r.z for r in res], "truth_by_seed": [r.truth for r in res]}
    print(f"{_name(run_dir)} {which}: median p {np.median(p):.3g}, below 0.05 "
          f"{np.mean(p < 0.05):.0%}, pooled p {out['pooled']:.3g}", flush=True)
    return out


def _name(run_dir: Path) -> str:
    return f"{run_dir.parent.name}/{run_dir.name}"


def _model_digest(run_dir: Path) -> str:
    """The tire model's identity: the exact posterior depends on it alone."""
    import hashlib

    return hashlib.sha256((run_dir / "model.pt").read_bytes()).hexdigest()


def _cells(r: dict | None) -> str:
    if r is None:
        return "| | | | | "
    p = r["p"]
    return (f"| {np.median(p):.3g} | {np.mean(p < 0.05):.0%} / {np.mean(p < 0.01):.0%} "
            f"({len(p)}) | {r['pooled']:.2g} | {r['z_mean']:+.3f} / {r['z_sd']:.3f} ")


def where_lines(rows: list[dict], labels: bool) -> list[str]:
    """Where q's ranks differ from the exact posterior's: on the replicates both ranked (the
    first --exact-seeds seeds), the z-scores' mean / sd by quintile of the truth
    (`run_sbc_by_truth`, what `rfe reference` reports for one SBC), and the prior's mass
    beyond the training labels' range."""
    from rfe_pyro.references.diagnostics import run_sbc_by_truth

    lines = ["On the replicates that both ranked, by quintile of the truth drawn: z mean / sd "
             "of q and of the exact posterior" + ("" if labels else "; and the share of the "
             "truths below and above the training labels' range (the model's prior beyond the "
             "data)") + ":", "",
             "| run | quintile | truth | q: z mean / sd | exact: z mean / sd |",
             "|---|---|---|---|---|"]
    for r in rows:
        q, e = r["q"], r["exact"]
        if e is None or r["shares"]:
            continue
        n = len(e["z_by_seed"])
        mu = np.concatenate(q["truth_by_seed"][:n])
        if not np.allclose(mu, np.concatenate(e["truth_by_seed"])):
            raise SystemExit(f"{r['run']}: q's and the exact posterior's replicates differ")
        by = run_sbc_by_truth(mu, np.concatenate(q["z_by_seed"][:n]),
                              np.concatenate(e["z_by_seed"]))
        for k, b in enumerate(by.summary()):
            lines.append(f"| {r['run']} | {k + 1} | {b['truth'][0]:.2f} to {b['truth'][1]:.2f} "
                         f"| {b['z_mean']:+.3f} / {b['z_sd']:.3f} | {b['ref_z_mean']:+.3f} / "
                         f"{b['ref_z_sd']:.3f} |")
        if not labels:
            lo, hi = q["labels"]
            lines.append(f"| {r['run']} | beyond the labels ({lo:.2f} to {hi:.2f}) | "
                         f"{100 * np.mean(mu < lo):.1f} % below, {100 * np.mean(mu > hi):.1f} "
                         "% above | | |")
    return lines


def _share_interval(k: int, n: int) -> str:
    """k of n with its exact (Clopper-Pearson) 95 % interval, in percent."""
    lo = stats.beta.ppf(0.025, k, n - k + 1) if k else 0.0
    hi = stats.beta.ppf(0.975, k + 1, n - k) if k < n else 1.0
    return f"{k} of {n} ({100 * k / n:.1f} %; 95 % interval {100 * lo:.1f}-{100 * hi:.1f} %)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--seeds", type=int, default=40, help="SBC seeds for q per run")
    ap.add_argument("--exact-seeds", type=int, default=10,
                    help="of those, the first N also for the exact posterior (quadrature "
                         "on 1,000 replicates: about 20 s each)")
    ap.add_argument("--labels", action="store_true",
                    help="mu from the prior restricted to the training labels' range "
                         "(rfe reference's default) instead of the whole prior")
    ap.add_argument("--jobs", type=int, default=2, help="processes (one thread each)")
    add_page_arguments(ap, "SBC repeated")
    args = ap.parse_args()
    if args.seeds < 1 or not 0 <= args.exact_seeds <= args.seeds or args.jobs < 1:
        ap.error("--seeds and --jobs must be >= 1 and --exact-seeds between 0 and --seeds")
    check_page(args)
    for r in args.runs:
        if not (r / "model.pt").is_file():
            ap.error(f"{r}: not a run folder (no model.pt)")
    digests = [_model_digest(r) for r in args.runs]
    first = {d: r for d, r in reversed(list(zip(digests, args.runs, strict=True)))}
    tasks = [(r, "q", args.seeds) for r in args.runs]
    tasks += [(first[d], "exact", args.exact_seeds) for d in dict.fromkeys(digests)
              if args.exact_seeds]
    with ProcessPoolExecutor(args.jobs) as pool:
        done = dict(zip([(t[0], t[1]) for t in tasks], pool.map(
            repeat, *zip(*tasks, strict=True), [args.labels] * len(tasks)), strict=True))
    rows = [{"run": _name(r), "q": done[(r, "q")], "exact": done.get((first[d], "exact")),
             "shares": None if first[d] == r else _name(first[d])}
            for r, d in zip(args.runs, digests, strict=True)]
    from rfe_pyro.references.compare import ReferenceConfig

    prior = "the training labels' range" if args.labels else "the model's whole prior"
    size = ReferenceConfig()
    lines = [f"mu from {prior}; {size.sbc_replicates:,} replicates and {size.sbc_draws} "
             "draws per SBC; p: the chi-square "
             "test of 20 rank bins; pooled: all seeds' ranks in one test; z: (mean - truth) "
             "/ sd of the posterior's draws.", "",
             "| run | q: median p | q: p < 0.05 / < 0.01 (seeds) | q: pooled p | q: z mean / "
             "sd | exact: median p | exact: p < 0.05 / < 0.01 (seeds) | exact: pooled p | "
             "exact: z mean / sd |", "|---|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['run']}" + (f" (the tire model of {r['shares']}: the same exact "
                                   "posterior)" if r["shares"] and r["exact"] else "")
              + f" {_cells(r['q'])}{_cells(r['exact'])}|" for r in rows]
    for name in ["q", "exact"]:
        # each tire model's exact posterior counted once
        p = np.concatenate([r[name]["p"] for r in rows if r[name] is not None
                            and not (name == "exact" and r["shares"])] or [np.zeros(0)])
        if len(p):
            below = [_share_interval(int((p < a).sum()), len(p)) for a in (0.05, 0.01)]
            lines += ["", f"{name}, all runs: p < 0.05 on {below[0]}; p < 0.01 on "
                      f"{below[1]}; the p-values against uniform, Kolmogorov-Smirnov p "
                      f"{stats.kstest(p, 'uniform').pvalue:.2g}."]
    if args.exact_seeds:
        lines += ["", *where_lines(rows, args.labels)]
    print("\n".join(lines))
    write_page(args, "SBC repeated over seeds: the guide and the exact posterior",
               "; see the script's docstring.", lines)


if __name__ == "__main__":
    main()
