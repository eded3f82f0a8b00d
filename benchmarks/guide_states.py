"""The guide's refit at the training rows' states against other states, the model frozen.

For each run (a cut fit with `--guide-fit simulated`), the guide's linear layers are
re-initialized under a fixed seed (`--init-seed`, 123) and it is refitted on draws from the
run's frozen model once per state distribution: by default at the training rows' states
(`--guide-states rows`, what the run did) and at half recombined states (`--guide-states
recombined`); `--states` names others (mirrored, envelope); `--guide NAME[:ARGS]` (and
`--guide-hidden`) refits a new guide of another family or size instead of the run's. Each
with the run's own schedule and early stopping. All refits start from the same initial guide
and meet the same model, so the state distribution (or the guide) is the only difference.
Each is scored on the test rows (maneuvers the training runs do not have): MSLL and coverage
against the truth, the guide's log loss above its model's exact posterior on 3,000 of them
(the amortization gap), and the reference check on 200 rows (mean KL, median |Δmean| / sd,
sd ratio, k̂ > 0.7). Run (a few minutes per run and refit on one core):

    R=runs/study/cont/p-mu---state--mixed-with-the-population-prior-on-held-out-runs
    .venv/bin/python benchmarks/guide_states.py $R-s0 $R-s1 --results docs/results.md \\
        --section 'guide states, continuous'
"""

from __future__ import annotations

import argparse
import copy
from pathlib import Path

import numpy as np
import torch
from _page import add_page_arguments, check_page, write_page  # the helper beside this script

STATES = ("rows", "recombined")  # the default comparison; --states names others
INIT_SEED = 123  # the initial guide's seed (--init-seed: another start of the same refit)


def _score(run, test, sub, exact_nll: float) -> dict:
    from rfe_pyro.evaluation.metrics import coverage
    from rfe_pyro.references.compare import run_exact_check

    run.model.eval()
    run.guide.eval()
    check = run_exact_check(run.model, run.guide, test)
    with torch.no_grad():
        q = run.guide.posterior(test.inputs, test.obs)
        msll = float(-q.log_prob(test.mu).mean())
        pit = q.cdf(test.mu).double().numpy()
        gap = float(-run.guide.posterior(sub.inputs, sub.obs).log_prob(sub.mu).mean()) - exact_nll
    return {"msll": msll, "cov": [coverage(pit, lv) for lv in (0.68, 0.95, 0.99)],
            "gap": gap, **{k: check[k] for k in ("kl_mean", "mean_diff_over_sd_median",
                                                 "sd_ratio_median", "khat_share_above_0_7")}}


def _fresh_guide(run, part: str, hidden: tuple[int, ...] | None, init_seed: int = INIT_SEED):
    """A new guide of family ``part`` (NAME[:ARGS]) for the run's frozen model, sharing its
    normalizer, built under a fixed seed: the refit then compares guide families too."""
    import dataclasses

    from guides import build_guide, guide_spec_from_dict
    from rfe_pyro.parts import parse_part

    name, args = parse_part(part)
    spec = dataclasses.replace(guide_spec_from_dict(run.config["guide"]), guide=name,
                               guide_args=args, imports={},
                               **({"hidden": hidden} if hidden else {}))
    torch.manual_seed(init_seed)
    return build_guide(spec, run.model.normalizer, run.model.prior, run.model.label_sigma,
                       num_rows=run.config["data"]["rows"])


def compare(run_dir: Path, rows: int, states_list: tuple[str, ...] = STATES,
            guide: str | None = None, hidden: tuple[int, ...] | None = None,
            patience: int | None = None, reverse_kl: float | None = None,
            init_seed: int = INIT_SEED) -> list[dict]:
    from rfe_pyro import load_run
    from rfe_pyro.data.tensors import TireData
    from rfe_pyro.evaluation.workflow import run_data
    from rfe_pyro.inference.refit import fit_guide
    from rfe_pyro.inference.svi import split_and_label
    from rfe_pyro.inference.train_config import TrainConfig
    from rfe_pyro.nets import reinitialized
    from rfe_pyro.references.nuts import quadrature_posterior

    run = load_run(run_dir)
    if run.config["train"].get("guide_fit") != "simulated":
        raise SystemExit(f"{run_dir}: not a run with --guide-fit simulated")
    tables = run_data(run)
    observe = tuple(run.config["model"]["observe"])
    train = TireData.from_frame(tables.train, observe)
    test = TireData.from_frame(tables.test, observe)
    g = torch.Generator().manual_seed(0)
    sub = test.subset(torch.randperm(len(test), generator=g)[:rows])
    exact_nll = float(quadrature_posterior(run.model, sub, grid_size=3001).nll.mean())
    if guide is not None or hidden is not None:
        run.guide = _fresh_guide(run, guide or run.config["guide"]["guide"], hidden, init_seed)
    reinitialized(run.guide, init_seed)  # one initial guide for every refit
    initial = copy.deepcopy(run.guide.state_dict())
    label = " ".join(filter(None, [guide or "the run's", "x".join(map(str, hidden or ())),
                                   f"patience {patience}" if patience else "",
                                   f"reverse KL {reverse_kl:g}" if reverse_kl else "",
                                   f"init seed {init_seed}" if init_seed != INIT_SEED else ""]))
    out = []
    for states in states_list:
        cfg = TrainConfig(**{**run.config["train"], "guide_states": states, "progress": False,
                             **({"patience": patience} if patience else {}),
                             **({"reverse_kl": reverse_kl} if reverse_kl is not None else {})})
        data, val, _ = split_and_label(train, None, cfg)
        run.guide.load_state_dict(initial)
        run.guide.train()
        torch.manual_seed(cfg.seed + 3)
        hist = fit_guide(run.model, run.guide, data, val, cfg)
        out.append({"run": run_dir.name, "states": states, "guide": label,
                    "seconds": hist["seconds"],
                    "steps": hist["steps_run"], "val": hist["best_val"],
                    **_score(run, test, sub, exact_nll)})
    return out


def main() -> None:
    from rfe_pyro.inference.train_config import GUIDE_STATES

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--rows", type=int, default=3000,
                    help="test rows for the gap to the model's exact posterior")
    ap.add_argument("--states", nargs="+", choices=GUIDE_STATES, default=list(STATES),
                    help="the refits' state distributions (--guide-states), each from the "
                    "same initial guide")
    ap.add_argument("--guide", metavar="NAME[:ARGS]", help="refit a new guide of this "
                    "family (e.g. flow:bins=16) instead of the run's")
    ap.add_argument("--guide-hidden", type=int, nargs="+", metavar="N",
                    help="the new guide's hidden sizes (default: the run's)")
    ap.add_argument("--patience", type=int, metavar="N",
                    help="the refits' early stopping: checks without improvement (default: "
                    "the run's)")
    ap.add_argument("--reverse-kl", type=float, metavar="W",
                    help="the refits' weight on the mode-seeking KL (default: the run's)")
    ap.add_argument("--init-seed", type=int, default=INIT_SEED,
                    help="the seed of the one initial guide: another start of the same refits")
    add_page_arguments(ap, "guide states")
    args = ap.parse_args()
    check_page(args)
    torch.set_num_threads(1)  # tiny networks, one process per core
    hidden = tuple(args.guide_hidden) if args.guide_hidden else None
    res = [r for run in args.runs
           for r in compare(run, args.rows, tuple(args.states), args.guide, hidden,
                            args.patience, args.reverse_kl, args.init_seed)]
    lines = ["| run | guide | states | test MSLL | coverage 68 / 95 / 99 | guide − exact, nats | "
             "KL(q‖exact) | median abs(Δmean)/sd | median sd ratio | k̂ > 0.7 % | "
             "held-out objective (the refit's validation) | refit steps / s |",
             "|---|" + "---|" * 11]
    for r in res:
        cov = " / ".join(f"{100 * c:.1f}" for c in r["cov"])
        lines.append(f"| {r['run']} | {r['guide']} | {r['states']} | {r['msll']:.3f} | {cov} "
                     f"| {r['gap']:.3f} "
                     f"| {r['kl_mean']:.3f} | {r['mean_diff_over_sd_median']:.3f} | "
                     f"{r['sd_ratio_median']:.3f} | {100 * r['khat_share_above_0_7']:.1f} | "
                     f"{r['val']:.3f} | {r['steps']} / {r['seconds']:.0f} |")
    print("\n".join(lines))
    for states in args.states:
        v = np.array([[r["msll"], r["gap"]] for r in res if r["states"] == states])
        print(f"{states}: mean test MSLL {v[:, 0].mean():.3f}, guide - exact {v[:, 1].mean():.3f}")
    write_page(args, "The guide's refit at states " + " / ".join(args.states),
               f"; the model frozen, one initial guide for every refit; the gap to the "
               f"model's exact posterior on {args.rows} test rows, the KL and k̂ on the "
               "reference check's 200.", lines)


if __name__ == "__main__":
    main()
