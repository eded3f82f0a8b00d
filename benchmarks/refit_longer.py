"""Would a longer refit help? Continue a run's guide refit, the model frozen, for more steps.

A refit that ran to its step limit (``guide_fit.convergence.reason`` "step limit reached",
its held-out objective still falling) may be short of its optimum. For each run this
continues the kept refit from the guide it ended with, at the learning rate it ended with
(the plateau schedule replayed on its recorded held-out curve: the paper-scale runs of the
default end at 2e-7 to 2.4e-6, down from 1e-3) or at ``--lr``, for ``--steps`` more steps on another
random stream, with the run's own objective, envelope and early stopping. The
continued run is written as a new run folder under ``--out`` (the run's files with the new
guide.pt and the continuation in history.json's ``guide_fit_continued``), so `rfe
evaluate`, `rfe reference` and benchmarks/sbc_repeat.py score it like any run; the run
itself is only read. Printed per run: the held-out objective of the run's kept guide (the
continuation's start, computed anew) and of the continued one, the steps, and the
continuation's envelope check. Run (about 15 minutes per 20,000 steps on one core
at paper scale):

    .venv/bin/python benchmarks/refit_longer.py RUN [RUN ...] --lr ended 3e-5 --out DIR --jobs 2
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from _page import add_page_arguments, check_page, write_page  # the helper beside this script

CONTINUE_SEED = 11  # the continuation's stream: config.seed + this (the refit drew others)


def final_lr(config, val_loss: list[float]) -> float:
    """The learning rate the refit ended at: its plateau schedule replayed on its
    held-out curve (the refit steps the schedule once per check, with these settings)."""
    import torch

    from rfe_pyro.inference.convergence import plateau_schedule

    opt = torch.optim.Adam([torch.nn.Parameter(torch.zeros(()))], lr=config.lr)
    sched = plateau_schedule(opt, config)
    for v in val_loss:
        sched.step(v)
    return float(opt.param_groups[0]["lr"])


def continue_refit(run_dir: Path, out: Path, steps: int, lr: float | None = None) -> dict:
    """Continue ``run_dir``'s refit for ``steps`` steps at ``lr`` (default: where it ended);
    write the result to ``out``."""
    import dataclasses

    import torch

    from rfe_pyro import load_run
    from rfe_pyro.data.outputs import building
    from rfe_pyro.data.tensors import TireData
    from rfe_pyro.evaluation.workflow import run_data
    from rfe_pyro.inference.convergence import kept_val
    from rfe_pyro.inference.refit import fit_guide
    from rfe_pyro.inference.runs import save_run
    from rfe_pyro.inference.svi import split_and_label
    from rfe_pyro.inference.train_config import TrainConfig, TrainingError

    torch.set_num_threads(1)  # tiny networks, one process per core
    run = load_run(run_dir)
    history = run.history
    done = history.get("guide_fit")
    if run.config["train"].get("guide_fit") != "simulated" or not done:
        raise SystemExit(f"{run_dir}: not a run with a simulated refit (--guide-fit simulated)")
    base = TrainConfig(**{**run.config["train"], "progress": False})
    ended = final_lr(base, done["val_loss"])
    lr = ended if lr is None else lr
    cfg = dataclasses.replace(base, lr=lr, guide_steps=steps, guide_restarts=1)
    train = TireData.from_frame(run_data(run).train, tuple(run.config["model"]["observe"]))
    data, val, _ = split_and_label(train, None, cfg)
    run.model.eval()
    run.guide.train()
    torch.manual_seed(cfg.seed + CONTINUE_SEED)
    try:
        cont = fit_guide(run.model, run.guide, data, val, cfg)
    except TrainingError as err:  # no better guide within the steps: nothing to write
        return {"run": f"{run_dir.parent.name}/{run_dir.name}", "lr": lr, "lr_ended": ended,
                "before": kept_val(done),
                "error": str(err)}
    config = {k: v for k, v in run.config.items() if k != "format_version"}
    config["refit_continued"] = {"from": str(run_dir.absolute()), "steps": steps, "lr": lr,
                                 "lr_ended": ended,
                                 "seed": cfg.seed + CONTINUE_SEED,
                                 "command": "benchmarks/refit_longer.py"}
    tire = run_dir / "tire.tir"
    with building(out, "run", command="benchmarks/refit_longer.py") as tmp:
        save_run(tmp, config=config, model=run.model, guide=run.guide, baseline=run.baseline,
                 history={**history, "guide_fit_continued": cont},
                 tire_text=tire.read_text() if tire.is_file() else None)
    return {"run": f"{run_dir.parent.name}/{run_dir.name}", "lr": lr, "lr_ended": ended,
            "before": kept_val(done),
            "start": cont["val_loss0"], "after": cont["best_val"],
            "steps_run": cont["steps_run"], "best_step": cont["best_step"],
            "reason": cont.get("convergence", {}).get("reason"),
            "envelope_kl": cont["envelope_check"]["envelope_kl_mean"],
            "envelope_kl_before": done["envelope_check"]["envelope_kl_mean"]
            if "envelope_check" in done else None,
            "seconds": cont["seconds"], "out": str(out)}


def _lr(text: str) -> float | None:
    """``--lr`` values: "ended" (the rate the refit ended at) or a positive number."""
    if text == "ended":
        return None
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"{text}: a learning rate must be > 0 (or 'ended')")
    return value


def _lr_name(lr: float | None) -> str:
    return "ended" if lr is None else f"{lr:g}"


def table_lines(res: list[dict]) -> list[str]:
    lines = ["| run | continued at lr | the refit ended at lr | held-out objective: the run's "
             "kept guide / continued | steps run (best) | why it stopped | envelope KL "
             "afterwards |",
             "|---|---|---|---|---|---|---|"]
    for r in res:
        if "error" in r:
            lines.append(f"| {r['run']} | {r['lr']:.2g} | {r['lr_ended']:.2g} | "
                         f"{r['before']:.5f} / no gain | | {r['error'][:80]} | |")
            continue
        lines.append(f"| {r['run']} | {r['lr']:.2g} | {r['lr_ended']:.2g} | {r['start']:.6f} "
                     f"/ {r['after']:.6f} | {r['steps_run']:,} ({r['best_step']:,}) | "
                     f"{r['reason']} | {r['envelope_kl']:.4f} |")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--steps", type=int, default=20000, help="steps more (a maximum: the "
                    "run's early stopping applies)")
    ap.add_argument("--out", type=Path, required=True, help="a folder for the continued "
                    "runs (one sub-folder per run, named after its parent and itself)")
    ap.add_argument("--lr", type=_lr, nargs="+", default=[None], metavar="LR",
                    help="the continuations' learning rates, each a continuation of every "
                    "run: 'ended' (the default: the rate the refit ended at) or a number")
    ap.add_argument("--jobs", type=int, default=1, help="processes (one thread each)")
    add_page_arguments(ap, "refit continued")
    args = ap.parse_args()
    if args.steps < 1 or args.jobs < 1:
        ap.error("--steps and --jobs must be >= 1")
    check_page(args)
    tasks = [(r, args.out / f"{r.parent.name}-{r.name}-lr-{_lr_name(lr)}", lr)
             for lr in args.lr for r in args.runs]
    for r, t, _ in tasks:
        if not (r / "model.pt").is_file():
            ap.error(f"{r}: not a run folder (no model.pt)")
        if t.exists():
            ap.error(f"{t}: exists already; pass another --out")
    with ProcessPoolExecutor(args.jobs) as pool:
        res = list(pool.map(continue_refit, *zip(*[(r, t, args.steps, lr) for r, t, lr in tasks],
                                                 strict=True)))
    for r in res:
        print(json.dumps(r))
    lines = table_lines(res)
    print("\n".join(lines))
    write_page(args, "A longer refit: a run's refit continued", f", {args.steps:,} steps at "
               "most, on another stream; the continued runs are in --out, scored by "
               "benchmarks/sbc_repeat.py (section \"SBC repeated, the refit continued\"). "
               "See the script's docstring.", lines)


if __name__ == "__main__":
    main()
