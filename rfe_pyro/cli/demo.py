"""``rfe demo``: simulate, train and evaluate on the built-in default, each step the command
itself, into one folder swapped in whole when complete."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager, redirect_stdout
from pathlib import Path

from rfe_pyro.cli.common import (
    COMMANDS,
    Help,
    StepFailed,
    add_force,
    add_quiet,
    check_file_target,
    copy_figures,
    seed_number,
)

__all__ = ["add_demo", "DEMO_STEPS", "DEMO_GUIDE_START"]

#: rfe demo's step limits per scale: (the tire model's fit, the guide's refit), chosen for
#: the 5 minutes. At the small scale, without the warm start, the model's held-out
#: objective at step 1,000 is within 0.003 nats/row of its best over 2,000 steps (seven
#: runs: the six demo seeds with R6 and the demo with R7). The refit got 4,000 steps when
#: the decoder's one stacked call made 4,000 cost what 3,000 had: on the six demo seeds its
#: held-out objective fell on five (0.030 nats/row on average; one kept its best of step
#: 3,000) and the envelope check's KL from 0.163 to 0.135 nats on average (no test rows)
DEMO_STEPS = {"small": (1000, 4000), "paper": (20000, 20000)}
#: rfe demo's one start of the guide's refit: a second (the default recipe's
#: ``--guide-start both``) costs one more refit, about 90 s at the small scale (4,000
#: steps, idle), which would take the demo past its 5 minutes; the guide as built was
#: measured over six demo seeds level with the guide as trained (gap 0.253 against 0.254,
#: benchmarks/demo_seeds.py)
DEMO_GUIDE_START = "built"


def _cmd_demo(args: argparse.Namespace) -> None:
    import json
    import time

    from rfe_pyro import cli
    from rfe_pyro.cli.threads import free_cores
    from rfe_pyro.data.outputs import building, check_target
    from rfe_pyro.inference.recipes import DEFAULT_RECIPE

    t0 = time.perf_counter()
    check_target(args.out, "demo", args.force)
    if args.results is not None:
        check_file_target(args.results, "--results", args.force, section="demo")
    steps = args.steps or DEMO_STEPS[args.scale][0]
    guide_steps = args.guide_steps or DEMO_STEPS[args.scale][1]
    quiet = ["--quiet"] if args.quiet else []
    with building(args.out, "demo", args.force, command="rfe demo") as tmp, \
            _shown_as(tmp, args.out):
        data, run = tmp / "data", tmp / "run"
        print(f"[1/3] simulating the {args.scale} dataset into {args.out / 'data'}")
        if (rc := cli.main(["simulate", "--out", str(data), "--scale", args.scale, "--seed",
                        str(args.seed), "--mu", args.mu, *quiet])) != 0:
            raise StepFailed("rfe demo: simulation failed", rc)
        free = free_cores()  # measured before the references' process starts
        beside = free >= 2
        with _references_beside(data, args.max_rows, beside) as references:
            print(f"[2/3] training rfe train's default recipe ({DEFAULT_RECIPE}; at most "
                  f"{steps} SVI steps, {guide_steps} for the guide's refit, from one start: "
                  f"--guide-start {DEMO_GUIDE_START}) into {args.out / 'run'}"
                  + (" (the test rows' references computed beside it)" if beside else ""))
            workers = ["--workers", str(free)] if beside else []
            if (rc := cli.main(["train", str(data), "--out", str(run), "--steps", str(steps),
                                "--guide-steps", str(guide_steps), "--seed", str(args.seed),
                                "--guide-start", DEMO_GUIDE_START, *workers, *quiet])) != 0:
                raise StepFailed("rfe demo: training failed", rc)
            given = references()
            print("[3/3] evaluating against the oracle, discrete Bayes and the L2 baseline")
            if (rc := cli.main(["evaluate", str(run), "--max-rows", str(args.max_rows),
                                *(["--references", str(given)] if given else []),
                                *quiet])) != 0:
                raise StepFailed("rfe demo: evaluation failed", rc)
    run = args.out / "run"
    metrics = json.loads((run / "eval" / "metrics.json").read_text())
    if args.results is not None:
        _write_results(args, run, metrics)
    print(f"demo done in {time.perf_counter() - t0:.0f} s; report: {run / 'eval' / 'report.md'}")


@contextmanager
def _references_beside(data: Path, max_rows: int, beside: bool, nice: int = 19,
                       ) -> Iterator[Callable[[], Path | None]]:
    """The references of ``data``'s test rows (most of the evaluation's time, and the data's
    alone), computed while the run trains when ``beside``: in a spawned process of the
    lowest priority (``nice``) on one thread, which takes the core the fit leaves idle (its
    refit runs one start) and yields every other one (the demo's run trained in 186.8 s beside it
    against 186.0 s alone, the same bytes), into a temporary file that the block removes.

    Yields ``ready()``: the file once computed, or None (not beside, or the worker failed:
    then a one-line note, and the evaluation computes them itself). An error or Ctrl-C
    leaving the block stops the worker (:func:`~rfe_pyro.processes.spawn_pool`)."""
    if not beside:
        yield lambda: None
        return
    import shutil
    import tempfile

    from rfe_pyro.processes import spawn_pool

    folder = Path(tempfile.mkdtemp(prefix="rfe-demo-references-"))
    path = folder / "references.npz"
    try:
        with spawn_pool(1) as pool:
            job = pool.submit(_references_in_worker, str(data), max_rows, str(path), nice)

            def ready() -> Path | None:
                try:
                    job.result()
                except Exception as exc:  # noqa: BLE001 - the evaluation computes them
                    print(f"(the references beside the training failed, {type(exc).__name__}: "
                          f"{exc}; the evaluation computes them)", file=sys.stderr)
                    return None
                return path

            yield ready
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def _references_in_worker(data: str, max_rows: int, path: str, nice: int) -> None:
    """:func:`~rfe_pyro.evaluation.workflow.dataset_references` of the default model's
    forces at ``rfe evaluate``'s settings, written to ``path``; at priority ``nice``, on
    one thread (a spawned process: the fit keeps its cores)."""
    if nice and hasattr(os, "nice"):
        os.nice(nice)
    import torch

    from models import ModelSpec
    from rfe_pyro.evaluation.evaluate import EvalConfig
    from rfe_pyro.evaluation.references import save_references
    from rfe_pyro.evaluation.workflow import dataset_references

    torch.set_num_threads(1)
    refs = dataset_references(data, ModelSpec().observe, EvalConfig(max_rows=max_rows,
                                                                    progress=False))
    save_references(refs, path)


@contextmanager
def _shown_as(tmp: Path, final: Path):
    """Print the final path where inner commands print the folder being built."""
    class _Out:
        def __init__(self, stream):
            self.stream = stream

        def write(self, text: str) -> int:
            return self.stream.write(text.replace(str(tmp), str(final)))

        def __getattr__(self, name: str):
            return getattr(self.stream, name)

    with redirect_stdout(_Out(sys.stdout)):
        yield


def _write_results(args: argparse.Namespace, run: Path, metrics: dict) -> None:
    """The demo's section of the results page and its figures (docs/img/results/)."""
    from rfe_pyro.data.validation import write_section
    from rfe_pyro.evaluation.report import render_results

    budget = [f"--{k.replace('_', '-')} {v}" for k in ("steps", "guide_steps")
              if (v := getattr(args, k)) is not None]
    cmd = " ".join(["rfe demo", "--scale", args.scale, "--mu", args.mu, "--seed",
                    str(args.seed), *budget, "--out", str(args.out), "--results",
                    str(args.results)])
    links = copy_figures(run / "eval", args.results, "demo")
    write_section(args.results, "demo", render_results(metrics, cmd, run / "eval", links))
    print(f"wrote the demo section of {args.results}")


def add_demo(sub) -> None:
    de = sub.add_parser("demo", help=COMMANDS["demo"],
                        description="The main job on the built-in default: simulate a dataset, "
                        "train the default model, evaluate it and print the Table II layout.",
                        formatter_class=Help)
    de.add_argument("--out", type=Path, default=Path("runs/demo"), help="demo folder "
                    "(data/ and run/ inside)")
    de.add_argument("--scale", choices=("small", "paper"), default="small",
                    help="dataset scale (see rfe simulate)")
    de.add_argument("--mu", choices=("discrete", "continuous"), default="discrete",
                    help="road friction levels (see rfe simulate)")
    de.add_argument("--seed", type=seed_number, default=0, help="random seed")
    de.add_argument("--steps", type=int, help="maximum SVI steps of the tire model's fit "
                    f"(default {DEMO_STEPS['small'][0]} small, {DEMO_STEPS['paper'][0]} paper)")
    de.add_argument("--guide-steps", type=int, metavar="N", help="maximum steps of the "
                    f"guide's refit (default {DEMO_STEPS['small'][1]} small, "
                    f"{DEMO_STEPS['paper'][1]} paper)")
    de.add_argument("--max-rows", type=int, default=20000, help="rows scored per split")
    de.add_argument("--results", type=Path,
                    help="also write the demo section of a results page (docs/results.md; "
                         "other sections, e.g. the study's, stay)")
    add_force(de, "demo")
    add_quiet(de)
    de.set_defaults(func=_cmd_demo)
