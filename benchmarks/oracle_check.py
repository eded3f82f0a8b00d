"""Is the noisy-input oracle calibrated, and where does its coverage on the test rows come from?

Every gap on the page is measured against the oracle (`rfe_pyro.references.oracle`), so it
is checked like any estimator. On the test rows `rfe evaluate` scores (its seeded subset of
a run's test split) this script scores the oracle (noisy-input and clean) in four cases that
differ in one thing each:

* **the test rows**: the rows as simulated (what `rfe evaluate` reports; its coverage is
  checked against the run's metrics.json);
* **fresh noise**: the rows' own friction and true states, the sensor noise drawn again
  (forces from the Magic Formula at the true states, as the simulator makes them);
* **friction shuffled**: the rows' friction values permuted among the rows, then as above:
  the same values of mu, no tie between a row's friction and its states;
* **its own null**: mu drawn per row from the oracle's prior (uniform on the data's range),
  then as above: every assumption the oracle makes holds except its flat prior on the true
  states, so its coverage is nominal up to sampling if that approximation is good.

The re-drawn cases run on ``--seeds`` seeds. Columns: coverage of the central 68 / 95 / 99 %
intervals, the PIT's Kolmogorov-Smirnov p, MSLL, and the 68 % coverage's sd and 95 %
interval by a bootstrap over the test runs (rows of one run share their friction and their
manoeuvre, so the runs, not the rows, are the independent units). It also prints how far
the simulator's noise-free forces are from the Magic Formula at the rows' true states (what
the oracle's likelihood assumes).

Run (about 75 s of oracle per case on one core):

    .venv/bin/python benchmarks/oracle_check.py RUN --seeds 2 --jobs 2
"""

from __future__ import annotations

import argparse
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from _page import add_page_arguments, check_page, write_page  # the helper beside this script
from scipy import stats

LEVELS = (0.68, 0.95, 0.99)
BINS = 9  # friction bins (0.1 wide on [0.1, 1]) for the weighted null and the table by mu
CASES = ("the test rows", "fresh noise", "friction shuffled", "its own null")
FORCES = ("Fx", "Fy", "Mz")


def _rows(run_dir: Path, rows: int, seed: int):
    """(test rows as `rfe evaluate` scores them, meta, tire, observe) of a run."""
    from rfe_pyro import load_run
    from rfe_pyro.evaluation.evaluate import subset_rows
    from rfe_pyro.evaluation.workflow import run_data, true_tire

    run = load_run(run_dir)
    data = run_data(run)
    if data.meta is None:
        raise SystemExit(f"{run_dir}: its data has no meta.json (simulated data needed)")
    tire, why = true_tire(data.meta, data.folder, run_dir)
    if tire is None:
        raise SystemExit(f"{run_dir}: {why}")
    table = subset_rows(data.test, rows, seed)
    return table, data.meta, tire, tuple(run.config["model"]["observe"])


def _true_forces(tire, table, mu: np.ndarray) -> dict[str, np.ndarray]:
    """The Magic Formula's forces at the rows' true states and speed, friction ``mu``: what
    the simulator computes (vehicle.py calls it the same way)."""
    import torch

    from rfe_pyro.physics.magic_formula import magic_formula

    def col(name: str) -> torch.Tensor:
        return torch.tensor(table[name].to_numpy(np.float64))

    m = torch.tensor(mu, dtype=torch.float64)
    with torch.no_grad():
        out = magic_formula(tire, col("Fz_true"), col("kappa_true"), col("alpha_true"), 0.0,
                            col("vx"), m, m, dtype=torch.float64)
    return {f: getattr(out, f).numpy() for f in FORCES}


def _case_rows(case: str, seed: int, table, meta: dict, tire):
    """The rows of one case: measured states and forces, friction (see the docstring)."""
    from rfe_pyro.references.oracle import oracle_prior_range
    from rfe_pyro.simulation.dataset import NoiseModel

    if case == CASES[0]:
        return table
    rng = np.random.default_rng([seed, CASES.index(case)])
    mu = table["mu"].to_numpy(np.float64)
    if case == "friction shuffled":
        mu = rng.permutation(mu)
    elif case == "its own null":
        mu = rng.uniform(*oracle_prior_range(meta["mu_mode"]), size=len(mu))
    true = {"kappa": table["kappa_true"].to_numpy(), "alpha": table["alpha_true"].to_numpy(),
            "Fz": table["Fz_true"].to_numpy(), **_true_forces(tire, table, mu)}
    noise = {k: meta["noise"][k] for k in ("force_std", "mz_std", "slip_rel_std")}
    meas = NoiseModel(**noise).measure(true, rng)
    out = table.copy()
    out["mu"] = mu
    for k, v in meas.items():
        out[k] = v
    for k, v in true.items():
        out[f"{k}_true"] = v
    return out


def _bin(mu: np.ndarray, mu_range: tuple[float, float]) -> np.ndarray:
    """Each friction's bin of BINS equal bins on ``mu_range`` (the ends in the end bins)."""
    edges = np.linspace(*mu_range, BINS + 1)
    return np.clip(np.searchsorted(edges, mu, side="right") - 1, 0, BINS - 1)


def _shares(mu: np.ndarray, mu_range: tuple[float, float]) -> np.ndarray:
    return np.bincount(_bin(mu, mu_range), minlength=BINS) / len(mu)


def weighted_coverage(pit: np.ndarray, mu: np.ndarray, target: np.ndarray,
                      mu_range: tuple[float, float]) -> list[float]:
    """Coverage (%) at LEVELS of rows whose friction ``mu`` was drawn uniformly, each row
    weighted by the share of ``target`` friction values in its bin over the uniform share:
    what the same posterior covers on rows with the target's friction distribution."""
    from rfe_pyro.evaluation.metrics import inside

    idx = _bin(mu, mu_range)
    w = (_shares(target, mu_range) / np.maximum(_shares(mu, mu_range), 1e-12))[idx]
    return [100 * float(np.sum(w * inside(pit, lv)) / np.sum(w)) for lv in LEVELS]


def score(run_dir: Path, case: str, seed: int, rows: int, boot: int) -> dict:
    """The oracle's scores in one case and seed."""
    import torch

    from rfe_pyro.evaluation.metrics import coverage, inside, run_coverage_spread
    from rfe_pyro.references.oracle import exact_posterior, oracle_prior_range

    torch.set_num_threads(1)  # one process per case: one thread each
    table, meta, tire, observe = _rows(run_dir, rows, 0)
    t = _case_rows(case, seed, table, meta, tire)
    noise = meta["noise"]
    y = t["mu"].to_numpy(np.float64)
    kw = dict(observe=observe, force_std=noise["force_std"], mz_std=noise["mz_std"],
              slip_rel_std=noise["slip_rel_std"], mu_range=oracle_prior_range(meta["mu_mode"]),
              mu_true=y)
    obs = t[list(observe)].to_numpy(np.float64)
    out = {"case": case, "seed": seed, "rows": len(t), "runs": int(t["run_id"].nunique()),
           "mu_range": list(kw["mu_range"])}
    for name, states, noisy in (("noisy", ["kappa", "alpha", "Fz"], True),
                                ("clean", ["kappa_true", "alpha_true", "Fz_true"], False)):
        post = exact_posterior(tire, t[states].to_numpy(), obs, noisy_inputs=noisy, **kw)
        pit = np.asarray(post.pit)
        spread = run_coverage_spread(pit, t["run_id"].to_numpy(), LEVELS[:1], boot, seed)
        out[name] = {"coverage": [100 * coverage(pit, lv) for lv in LEVELS],
                     "ks_p": float(stats.kstest(pit, "uniform").pvalue),
                     "msll": float(np.mean(post.nll)),
                     "boot_sd": 100 * spread.sd[LEVELS[0]],
                     "boot_95": [100 * q for q in spread.interval[LEVELS[0]]]}
        if case == "its own null":  # the null's rows weighted to the test rows' friction
            out[name]["weighted"] = weighted_coverage(pit, y, table["mu"].to_numpy(),
                                                      kw["mu_range"])
            idx = _bin(y, kw["mu_range"])
            out[name]["by_mu"] = {"hits": np.bincount(idx, inside(pit, LEVELS[0]),
                                                      BINS).tolist(),
                                  "rows": np.bincount(idx, minlength=BINS).tolist()}
    if case == CASES[0]:
        out["test_share"] = _shares(y, kw["mu_range"]).tolist()
    return out


def force_check(run_dir: Path, rows: int) -> dict[str, float]:
    """Largest |simulator's noise-free force - Magic Formula at the true states| per force."""
    table, _, tire, _ = _rows(run_dir, rows, 0)
    mf = _true_forces(tire, table, table["mu"].to_numpy(np.float64))
    return {f: float(np.abs(mf[f] - table[f"{f}_true"].to_numpy()).max()) for f in FORCES}


def _recorded(run_dir: Path) -> list[float] | None:
    import json

    path = run_dir / "eval" / "metrics.json"
    if not path.is_file():
        return None
    cov = json.loads(path.read_text()).get("oracle", {}).get("mu", {}).get("coverage", {})
    keys = [str(round(100 * lv)) for lv in LEVELS]
    return [100 * cov[k] for k in keys] if all(k in cov for k in keys) else None


def _fmt(values: list[float]) -> str:
    return " / ".join(f"{v:.1f}" for v in values)


def table_lines(res: list[dict]) -> list[str]:
    lines = ["| case | seed | noisy-input oracle: coverage 68 / 95 / 99 | 68 % run-bootstrap sd "
             "[95 % interval] | PIT KS p | MSLL | weighted to the test rows' friction | "
             "clean oracle: coverage 68 / 95 / 99 | 68 % sd [95 %] | weighted |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in res:
        n, c = r["noisy"], r["clean"]
        lines.append(
            f"| {r['case']} | {r['seed'] if r['case'] != CASES[0] else '-'} | "
            f"{_fmt(n['coverage'])} | {n['boot_sd']:.2f} [{_fmt(n['boot_95'])}] | "
            f"{n['ks_p']:.2g} | {n['msll']:.3f} | {_fmt(n.get('weighted', []))} | "
            f"{_fmt(c['coverage'])} | {c['boot_sd']:.2f} [{_fmt(c['boot_95'])}] | "
            f"{_fmt(c.get('weighted', []))} |")
    return lines


def by_mu_lines(res: list[dict]) -> list[str]:
    """The null's 68 % coverage per friction bin (its seeds pooled) beside the test rows'
    share of each bin: where a posterior calibrated on average over- and under-covers."""
    null = [r for r in res if r["case"] == "its own null"]
    share = res[0]["test_share"]
    edges = np.linspace(*res[0]["mu_range"], BINS + 1)
    lines = ["Its own null's 68 % coverage by the true friction (all seeds), and how the test "
             "rows' friction is spread over the same bins (a uniform prior puts "
             f"{100 / BINS:.1f} % in each):", "",
             "| friction | " + " | ".join(f"{a:.2g}-{b:.2g}" for a, b in zip(
                 edges[:-1], edges[1:], strict=True)) + " |",
             "|---|" + "---|" * BINS]
    for name in ("noisy", "clean"):
        hits = np.sum([r[name]["by_mu"]["hits"] for r in null], axis=0)
        rows = np.sum([r[name]["by_mu"]["rows"] for r in null], axis=0)
        lines.append(f"| {name} oracle, null: 68 % coverage | "
                     + " | ".join(f"{100 * h / max(n, 1):.1f}" for h, n in zip(hits, rows,
                                                                         strict=True)) + " |")
    lines.append("| the test rows' share, % | " + " | ".join(f"{100 * v:.1f}" for v in share)
                 + " |")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path, help="a run whose test rows (and observed forces) "
                    "`rfe evaluate` scored")
    ap.add_argument("--rows", type=int, default=30000, help="test rows (evaluate's subset)")
    ap.add_argument("--seeds", type=int, default=2, help="seeds of the re-drawn cases")
    ap.add_argument("--boot", type=int, default=2000, help="bootstrap resamples of the runs")
    ap.add_argument("--jobs", type=int, default=1, help="processes (one per case and seed)")
    add_page_arguments(ap, "oracle checked against its own null")
    args = ap.parse_args()
    if not (args.run / "config.json").is_file():
        raise SystemExit(f"{args.run}: not a run folder (no config.json); pass one that "
                         "`rfe train` wrote")
    if args.rows < 10 or args.seeds < 1 or args.boot < 100 or args.jobs < 1:
        raise SystemExit("--rows must be >= 10, --seeds and --jobs >= 1, --boot >= 100")
    check_page(args)
    forces = force_check(args.run, args.rows)
    print("simulator's noise-free forces against the Magic Formula at the true states, "
          "largest |difference|: " + ", ".join(f"{f} {v:.2g}" for f, v in forces.items()))
    tasks = [(CASES[0], 0)] + [(c, s) for c in CASES[1:] for s in range(args.seeds)]
    with ProcessPoolExecutor(args.jobs) as pool:
        futures = [pool.submit(score, args.run, c, s, args.rows, args.boot) for c, s in tasks]
        res = [f.result() for f in futures]
    recorded = _recorded(args.run)
    lines = table_lines(res) + [""] + by_mu_lines(res)
    print("\n".join(lines))
    if recorded is not None:
        print(f"metrics.json's oracle coverage: {_fmt(recorded)}")
    about = (f" on {res[0]['rows']:,} test rows of {res[0]['runs']} test runs (`rfe evaluate`'s "
             "subset); see the script's docstring for the cases. The simulator's noise-free "
             "forces differ from the Magic Formula at the rows' true states by at most "
             + ", ".join(f"{v:.2g}" for v in forces.values()) + " (Fx N, Fy N, Mz N m).")
    write_page(args, "The oracle checked against its own null", about, lines)


if __name__ == "__main__":
    main()
