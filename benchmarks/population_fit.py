"""Which labels should a learned prior's population weight be fitted to?

A StatePrior with ``population_mix`` mixes p(mu | state) with the population prior by a weight
w fitted to labels it did not learn from: the held-out runs' ("held_out", two runs at small
scale) or every training run's out of fold, folds of runs ("cross_fit") or one maneuver out at
a time ("cross_fit_maneuvers"; :func:`rfe_pyro.inference.prior_fit.cross_fitted_kernel`). For
each trained run this fits w again the ways ``--fits`` names (by default those three), as
training did (the same held-out runs and labels; each fold for the tire model's best step), and
scores the run's model's exact posterior (quadrature) on the same test rows under each w: the
coverage of the truth by its central 68 / 95 / 99 % intervals, its log loss and whether every
level is within 4 points. The guide is not refitted: a guide refitted to the model inherits its
exact posterior's coverage (within 0.1-3 points on the second tire's runs, `gap_split.py`), so
this weighs the two fits on a run without retraining it. Run (minutes per run on one core):

    .venv/bin/python benchmarks/population_fit.py RUN_DIR [RUN_DIR ...] --rows 6000
"""

from __future__ import annotations

import argparse
from concurrent.futures import ProcessPoolExecutor
from functools import partial
from pathlib import Path

import numpy as np
import torch
from _page import (  # the helpers beside this script
    NOMINAL,
    add_page_arguments,
    check_page,
    spread_cell,
    within_points,
    write_page,
)

#: the fits this can weigh, and their names in the table: "cross_fit" with every fold at the
#: run's first learning rate (``fold_rates="first"``, the default), "cross_fit_schedule"
#: with the folds at the run's schedule replayed step by step (``fold_rates="schedule"``);
#: "held_out_fresh" fits w to the held-out runs as training does, but under a p(mu | state)
#: fitted afresh on the training runs' labels alone, as a fold is: the held-out runs scored
#: by a fold's kind of fit, which tells the fit's part in w from the runs'
LABELS = {"held_out": "held-out", "held_out_fresh": "held-out, a fold's fit",
          "cross_fit": "runs out of fold",
          "cross_fit_schedule": "runs out of fold at the run's rates",
          "cross_fit_maneuvers": "maneuvers out of fold"}
DEFAULT_FITS = ("held_out", "cross_fit", "cross_fit_maneuvers")


def weigh(run_dir: Path, rows: int, seed: int, grid: int,
          fits: tuple[str, ...] = DEFAULT_FITS) -> dict:
    """Each fit in ``fits`` of ``run_dir``'s population weight and its model's exact
    posterior's scores on at most ``rows`` test rows under each."""
    from rfe_pyro import load_run
    from rfe_pyro.data.tensors import TireData
    from rfe_pyro.evaluation.metrics import coverage
    from rfe_pyro.evaluation.workflow import run_data
    from rfe_pyro.inference.svi import recalibrate_prior
    from rfe_pyro.inference.train_config import TrainConfig
    from rfe_pyro.references.nuts import quadrature_posterior

    run = load_run(run_dir)
    rd = run.config
    prior = run.model.prior
    if not getattr(prior, "population_mix", False):
        raise SystemExit(f"{run_dir}: its prior has no population weight (a StatePrior with "
                         "population_mix=true is needed)")
    data = run_data(run)
    observe = tuple(rd["model"]["observe"])
    config = TrainConfig(**{**rd["train"], "progress": False})
    train = TireData.from_frame(data.train, observe)
    test = TireData.from_frame(data.test.sample(min(rows, len(data.test)), random_state=seed),
                               observe)
    saved = float(prior.population_weight)
    # what training fitted: "auto" resolved to one fit by the run's split
    own = (run.history.get("prior_calibration") or {}).get("fit", prior.population_fit)
    if own == "cross_fit" and getattr(prior, "fold_rates", "first") == "schedule":
        own = "cross_fit_schedule"
    out: dict = {"run": str(run_dir), "rows": len(test), "saved_w": saved, "own_fit": own,
                 "fits": list(fits)}
    for fit in fits:
        scheduled = fit == "cross_fit_schedule"
        cal = (held_out_refitted(prior, train, config, int(run.history["best_step"]))
               if fit == "held_out_fresh" else
               recalibrate_prior(run.model, train, config, int(run.history["best_step"]),
                                 "cross_fit" if scheduled else fit, run.history.get("lr", ()),
                                 "schedule" if scheduled else "first"))
        exact = quadrature_posterior(run.model, test, grid_size=grid)
        out[fit] = {"w": cal["population_weight"], "folds": cal.get("folds"),
                    "seconds": cal.get("seconds"), "nll": float(np.mean(exact.nll)),
                    "coverage": [100 * coverage(exact.pit, lv / 100) for lv in NOMINAL]}
    # the run's own fit done again is its saved w: the reconstruction is the training's
    out["own_matches"] = abs(out[own]["w"] - saved) < 1e-6 if own in out else None
    return out


def held_out_refitted(prior, train, config, steps: int) -> dict:
    """``prior``'s w fitted to the held-out runs' labels under the kernel of a p(mu | state)
    fitted afresh on the training runs' labels alone (the run's first learning rate for the
    tire model's best ``steps``), as a cross-fit's fold is fitted: the two groups (training
    rows, held-out rows) are the cross-fit's two folds, and the held-out rows' out-of-fold
    kernel is the one fitted on the training rows (the other fold's fit, on the held-out
    labels, is not used: a diagnostic's cost, not training's)."""
    from rfe_pyro.inference.prior_fit import cross_fitted_kernel
    from rfe_pyro.inference.svi import training_split

    data, val, mu, labels = training_split(train, config)
    groups = torch.cat([torch.zeros(len(data), dtype=torch.long),
                        torch.ones(len(val), dtype=torch.long)])
    (loc, scale), done = cross_fitted_kernel(
        prior, torch.cat([data.inputs, val.inputs]), torch.cat([mu, labels]), groups,
        lrs=[config.lr] * steps, batch_size=config.batch_size, seed=config.seed, folds=2)
    n = len(data)
    return {**prior.calibrate(val.inputs, labels, (loc[n:], scale[n:])), **done}


def _name(run: str, runs: list[str]) -> str:
    p = Path(run)
    clash = [Path(r).name for r in runs].count(p.name) > 1
    return f"{p.parent.name}/{p.name}" if clash else p.name


def table(out: list[dict]) -> list[str]:
    runs = [r["run"] for r in out]
    fits = out[0]["fits"]
    head = " / ".join(LABELS[f] for f in fits)
    lines = [f"| run | rows | w {head} | cross-fit folds, s | "
             + " | ".join(f"coverage, {LABELS[f]} w" for f in fits)
             + f" | -log p {head} | within 4 points |", "|---|---|---|---|"
             + "---|" * len(fits) + "---|---|"]
    for r in out:
        ok = within_points(np.array([r[f]["coverage"] for f in fits]))
        mark = ("" if r["own_matches"] is not False
                else f" (its own {r['own_fit']} w is not the saved one!)")
        lines.append(
            f"| {_name(r['run'], runs)} | {r['rows']} | "
            + " / ".join(f"{r[f]['w']:.3f}" for f in fits) + mark + " | "
            + ", ".join(f"{r[f]['folds']} in {r[f]['seconds']:.0f}" for f in fits
                        if r[f]["folds"]) + " | "
            + " | ".join(" / ".join(f"{v:.1f}" for v in r[f]["coverage"]) for f in fits)
            + " | " + " / ".join(f"{r[f]['nll']:.3f}" for f in fits) + " | "
            + " / ".join("yes" if k else "no" for k in ok) + " |")
    if len(out) > 1:
        cells = []
        for f in fits:
            cov = np.array([r[f]["coverage"] for r in out])
            cells.append("<br>".join(spread_cell(cov[:, j], ".1f") for j in range(3)))
        nll = " / ".join(f"{np.mean([r[f]['nll'] for r in out]):.3f}" for f in fits)
        n = " / ".join(str(int(within_points(np.array([r[f]["coverage"] for r in out])).sum()))
                       for f in fits)
        lines.append(f"| over the runs: mean (sd) [min, max] | | | | {' | '.join(cells)} | "
                     f"{nll} | {n} of {len(out)} |")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--rows", type=int, default=6000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--grid", type=int, default=801)
    ap.add_argument("--fits", nargs="+", choices=list(LABELS), default=list(DEFAULT_FITS),
                    help="the fits to weigh (cross_fit_schedule: the cross-fit with its "
                         "folds at the run's learning rates step by step)")
    ap.add_argument("--jobs", type=int, default=1, help="runs weighed at once (one per core)")
    add_page_arguments(ap, "population weight: held-out runs or cross-fitted")
    args = ap.parse_args()
    check_page(args)
    if args.jobs < 1:
        ap.error("--jobs: at least 1")
    torch.set_num_threads(1)  # tiny networks, per-row quadrature: one thread is fastest
    out = []
    with ProcessPoolExecutor(args.jobs, initializer=torch.set_num_threads,
                             initargs=(1,)) as pool:
        one = partial(weigh, rows=args.rows, seed=args.seed, grid=args.grid,
                      fits=tuple(args.fits))
        for res in pool.map(one, args.runs):
            out.append(res)
            print(table(out[-1:])[-1], flush=True)
    lines = table(out)
    print("\n".join(lines))
    write_page(args, "The population weight: fitted to the held-out runs or cross-fitted",
               "; each run's model's exact posterior (quadrature, not the guide) on the same "
               "test rows under w fitted to the held-out runs and to every training run out "
               f"of fold ({', '.join(LABELS[f] for f in args.fits)}); coverage at 68 / 95 "
               "/ 99 %, mean -log density at the truth; the last row the mean (sd) [min, max] "
               "over the runs and how many are within 4 points at every level.", lines)


if __name__ == "__main__":
    main()
