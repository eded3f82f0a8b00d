"""Where does the gap to the oracle sit: in the tire model or in the amortized guide?

For each run, on the same test rows, the log loss at the truth (mean -log density) and the
MAE of the posterior mean of

* the guide q(mu | F) (what the estimator answers),
* the run's own model's exact posterior p_theta(mu | F) by quadrature (what q should be),
* the run's model's likelihood under the data's prior (the oracle's uniform one): with the
  oracle's prior row it splits the model's gap into its likelihood and its prior,
* the noisy-input oracle under the data's prior and under the run's own prior (the true
  tire with the model's prior: how much of the gap the prior alone explains),

and the coverage of the truth by each one's central 68 / 95 / 99 % intervals: a guide that
matches its model's exact posterior inherits that posterior's coverage.

A model row far above the oracle means the decoder's likelihood is the gap; a guide row far
above its model's means the amortization is; the model under the data's prior against the
oracle under it is the likelihood alone. Run (a few minutes per run on one core):

    .venv/bin/python benchmarks/gap_split.py runs/study/cont/normal-guide--default-s0 ...
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from _page import add_page_arguments, check_page, write_page  # the helper beside this script

_ORACLE: dict = {}


LEVELS = (0.68, 0.95, 0.99)


def _scores(nll: float, mae: float, pit: np.ndarray) -> tuple[float, ...]:
    """(NLL, MAE, coverage at each of LEVELS) of one posterior family on the rows."""
    from rfe_pyro.evaluation.metrics import coverage

    return (nll, mae, *(coverage(np.asarray(pit, dtype=float), lv) for lv in LEVELS))


def _grid_scores(grid: np.ndarray, dens: np.ndarray, mu: np.ndarray) -> tuple[float, ...]:
    from rfe_pyro.references.oracle import grid_cdf

    dens = dens / np.trapezoid(dens, grid, axis=1)[:, None]
    at = np.array([np.interp(m, grid, row) for m, row in zip(mu, dens, strict=True)])
    cdf = grid_cdf(grid, dens)
    pit = np.array([np.interp(m, grid, row) for m, row in zip(mu, cdf, strict=True)])
    mean = np.trapezoid(dens * grid, grid, axis=1)
    return _scores(float(-np.log(np.maximum(at, 1e-300)).mean()),
                   float(np.abs(mean - mu).mean()), pit)


def split(run_dir: Path, rows: int, seed: int) -> dict:
    from rfe_pyro import load_run
    from rfe_pyro.data.tensors import TireData
    from rfe_pyro.evaluation.workflow import run_data
    from rfe_pyro.physics.tir import read_tir
    from rfe_pyro.references.nuts import quadrature_posterior
    from rfe_pyro.references.oracle import exact_posterior, grid_read_outs, oracle_prior_range

    run = load_run(run_dir)
    rd = run_data(run)
    if rd.meta is None or rd.folder is None:
        raise SystemExit(f"{run_dir}: its data has no meta.json (simulated data needed)")
    observe = tuple(run.config["model"]["observe"])
    df = rd.test.sample(min(rows, len(rd.test)), random_state=seed)
    data = TireData.from_frame(df, observe)
    mu = data.mu.numpy()
    exact = quadrature_posterior(run.model, data, grid_size=3001)
    with torch.no_grad():
        q = run.guide.posterior(data.inputs, data.obs)
        mu_t = data.mu.to(data.inputs.dtype)
        guide = _scores(float(-q.log_prob(mu_t).mean()), float((q.mean - data.mu).abs().mean()),
                        q.cdf(mu_t).double().numpy())
    noise = rd.meta["noise"]
    tire = read_tir(rd.folder / "tire_front.tir")
    lo, hi = oracle_prior_range(rd.meta["mu_mode"])
    key = (str(rd.folder.resolve()), rows, seed, observe)
    if key not in _ORACLE:  # the same rows of one dataset: one oracle for all its runs
        _ORACLE[key] = exact_posterior(
            tire, df[["kappa", "alpha", "Fz"]].to_numpy(), data.obs.numpy(), observe,
            noise["force_std"], noise["mz_std"], noise["slip_rel_std"], mu_range=(0.005, 1.8),
            grid_size=1796)
    wide = _ORACLE[key]
    g = wide.grid
    with torch.no_grad():  # the run's own population prior on the oracle's grid
        lp = run.model.prior_dist(data.inputs).log_prob(
            torch.as_tensor(g, dtype=data.inputs.dtype)[:, None].expand(-1, len(data)))
    own = wide.density * np.exp(lp.double().numpy().T - lp.double().numpy().max())
    flat = wide.density * ((g >= lo) & (g <= hi))[None]
    # the model's likelihood alone (its own observation density), on the data's range
    grid = torch.linspace(lo, hi, 3001, dtype=torch.float64)
    tt = data.mu.double().clamp(lo, hi)
    with torch.no_grad():
        like = torch.cat([run.model.likelihood_dist(
            grid[i: i + 256, None].expand(-1, len(data)).to(data.inputs.dtype),
            data.inputs).log_prob(data.obs).T.double() for i in range(0, len(grid), 256)]
            + [run.model.likelihood_dist(tt.to(data.inputs.dtype), data.inputs)
               .log_prob(data.obs).double()[:, None]], 1)
    model_flat = grid_read_outs(grid, like, tt)
    return {"run": str(run_dir), "rows": len(data),
            "guide": guide,
            "model exact": _scores(float(exact.nll.mean()), float(np.abs(exact.mean - mu).mean()),
                                   exact.pit),
            "model, data prior": _scores(float(model_flat["nll"].mean()),
                                         float(np.abs(model_flat["mean"].numpy() - mu).mean()),
                                         model_flat["pit"].double().numpy()),
            "oracle, data prior": _grid_scores(g, flat, mu),
            "oracle, run's prior": _grid_scores(g, own, mu)}


def _names(runs: list[str]) -> list[str]:
    """The runs' names in the tables: each one's folder, with the folder above it where the
    folder alone does not tell them apart (a demo's ``run``; one configuration's runs on
    several datasets)."""
    paths = [Path(r) for r in runs]
    short = [p.name for p in paths]
    return [f"{p.parent.name}/{p.name}" if p.name == "run" or short.count(p.name) > 1
            else p.name for p in paths]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--rows", type=int, default=3000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, help="also write the figures here")
    add_page_arguments(ap, "gap split")  # its --force also replaces an existing --json file
    args = ap.parse_args()
    check_page(args)
    if args.json is not None and args.json.exists() and not args.force:
        ap.error(f"--json {args.json}: exists; pass --force to replace it, or give a new name")
    torch.set_num_threads(1)  # per-row work on tiny networks: one thread is fastest
    out = [split(r, args.rows, args.seed) for r in args.runs]
    cols = ("guide", "model exact", "model, data prior", "oracle, data prior",
            "oracle, run's prior")
    names = _names([r["run"] for r in out])
    lines = ["| run | rows | " + " | ".join(f"{c} NLL / MAE" for c in cols) + " |",
             "|---|---|" + "---|" * len(cols)]
    for name, r in zip(names, out, strict=True):
        cells = " | ".join(f"{r[c][0]:.3f} / {r[c][1]:.4f}" for c in cols)
        lines.append(f"| {name} | {r['rows']} | {cells} |")
    # a guide that matches its model inherits the model's coverage: where the model's exact
    # posterior is over- or under-confident, closing KL(q || exact) moves coverage off nominal
    lines += ["", "Coverage of the truth by the central 68 / 95 / 99 % intervals of each, %:", "",
              "| run | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    for name, r in zip(names, out, strict=True):
        cells = " | ".join(" / ".join(f"{100 * v:.1f}" for v in r[c][2:]) for c in cols)
        lines.append(f"| {name} | {cells} |")
    print("\n".join(lines))
    write_page(args, "Where the gap to the oracle sits: likelihood, prior or guide",
               f" on each run's test rows (at most {args.rows}, the rows column); mean -log "
               "density at the true friction and "
               "MAE of the posterior mean. The model under the data's prior against the oracle "
               "under it is the decoder's likelihood alone; the model's exact posterior against "
               "the model under the data's prior is its prior; the guide against the model's "
               "exact posterior is the amortization.", lines)
    if args.json is not None:
        from rfe_pyro.data.validation import atomic_path

        with atomic_path(args.json) as tmp:  # a failure leaves the old file as it was
            tmp.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
