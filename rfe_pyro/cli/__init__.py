"""The ``rfe`` command line. The only module of rfe_pyro that may import concrete models
and guides; each subcommand turns its arguments into a config and calls library code."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from contextlib import contextmanager, redirect_stdout
from pathlib import Path

__all__ = ["main", "build_parser", "COMMANDS"]


class CLIError(Exception):
    """An error to print as one line, without a traceback."""


class StepFailed(Exception):
    """A command run inside another (``rfe demo``'s steps) failed with exit ``code``, its
    own message printed already: the outer command exits with the same code."""

    def __init__(self, message: str, code: int) -> None:
        super().__init__(message)
        self.code = code


def _figure_format(path: Path, flag: str) -> str:
    """The image format a figure path asks for, or a one-line refusal."""
    from matplotlib.figure import Figure

    fmt = path.suffix.lstrip(".").lower()
    supported = Figure().canvas.get_supported_filetypes()
    if fmt not in supported:
        raise CLIError(f"{flag} {path}: unknown image format {path.suffix or '(none)'!r}; use "
                       f"one of {', '.join('.' + k for k in sorted(supported))}")
    return fmt


def _figure_folder(section: str) -> str:
    """The folder (under the page's img/) that holds a section's figures."""
    return "results" if section == "demo" else "".join(
        c if c.isalnum() else "-" for c in section)


def _check_file_target(path: Path, flag: str, force: bool, section: str | None = None,
                       ) -> None:
    """An output file path that can be written: not a folder, in a writable folder, and not
    an existing file unless ``force`` (it is replaced whole, by rename, when complete). With
    ``section``, the file is a shared page: only that section is replaced, so only an
    earlier section of that name needs ``force``."""
    import os

    from rfe_pyro.data.validation import has_section

    if path.is_dir():
        raise CLIError(f"{flag} {path}: is a folder; give a file name, e.g. {path / 'out.csv'}")
    try:
        earlier = section is not None and has_section(path, section)
    except UnicodeDecodeError:
        raise CLIError(f"{flag} {path}: is not a text (Markdown) page; give a .md file") from None
    if earlier and not force:
        raise CLIError(f"{flag} {path}: holds a {section!r} section already; pass --force to "
                       "replace that section (the rest of the page stays), or give a new file")
    figures = path.parent / "img" / _figure_folder(section) if section is not None else None
    if figures is not None and not earlier and not force and figures.is_dir() and any(
            figures.glob("*.png")):
        raise CLIError(f"{flag} {path}: {figures} holds figures this page's {section!r} "
                       "section did not write; pass --force to replace them, or give a page "
                       "in another folder")
    if section is None and path.exists() and not force:
        raise CLIError(f"{flag} {path}: exists; pass --force to replace it, or give a new "
                       "file name")
    parent = path.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not os.access(parent, os.W_OK | os.X_OK):
        raise CLIError(f"{flag} {path}: cannot write in {parent} (permission denied)")


def _cmd_tire(args: argparse.Namespace) -> None:
    from rfe_pyro.data.validation import atomic_path, read_csv_strict
    from rfe_pyro.physics.tir import read_tir
    from rfe_pyro.physics.tire_table import evaluate_table

    if args.inputs is None and args.plot is None:
        raise CLIError("rfe tire: give --inputs IN.csv --out OUT.csv, or --plot OUT.png")
    if args.inputs is not None and args.out is None:
        raise CLIError("rfe tire: --inputs needs --out OUT.csv")
    if args.out is not None:
        _check_file_target(args.out, "--out", args.force)
    fmt = None
    if args.plot is not None:
        _check_file_target(args.plot, "--plot", args.force)
        fmt = _figure_format(args.plot, "--plot")
    tire = read_tir(args.tir)
    if args.inputs is not None:
        if not args.inputs.is_file():
            raise CLIError(f"--inputs {args.inputs}: no such file")
        res = evaluate_table(tire, read_csv_strict(args.inputs), source=str(args.inputs))
        with atomic_path(args.out) as tmp:
            res.to_csv(tmp, index=False, float_format="%.17g")
        n = int(res["clamped"].sum())
        note = (f"; {n} row(s) had inputs outside the tire file's range and were evaluated "
                "at its limits (column 'clamped')") if n else ""
        print(f"wrote {len(res)} rows to {args.out}{note}")
    if args.plot is not None:
        from rfe_pyro.plots import plot_tire_curves

        fig = plot_tire_curves(tire)
        with atomic_path(args.plot) as tmp:
            fig.savefig(tmp, dpi=110, format=fmt)
        print(f"wrote {args.plot}")


def _cmd_simulate(args: argparse.Namespace) -> None:
    import time

    import pandas as pd

    from rfe_pyro.data.outputs import check_target
    from rfe_pyro.plots import plot_coverage, plot_maneuver_overview
    from rfe_pyro.simulation.dataset import (
        SimConfig,
        simulate_dataset,
        summary_table,
        write_dataset,
    )

    check_target(args.out, "dataset", args.force)
    try:
        cfg = SimConfig(seed=args.seed, scale=args.scale, mu_mode=args.mu, rate=args.rate,
                        tire_front=str(args.tire) if args.tire else None,
                        tire_rear=str(args.tire_rear) if args.tire_rear else None)
    except ValueError as exc:
        raise CLIError(f"rfe simulate: {exc}") from None
    tires = cfg.tires()
    t0 = time.perf_counter()
    if args.scenario == "trailer":
        from rfe_pyro.simulation.dataset import simulate_trailer_dataset

        train, test, meta = simulate_trailer_dataset(cfg)
        tires = (tires[0], tires[0])
    else:
        train, test, meta = simulate_dataset(cfg, progress=not args.quiet)
    figs = {} if args.no_figures else {
        "coverage.png": plot_coverage(train, test),
        "maneuvers.png": plot_maneuver_overview(pd.concat([train, test]))}
    write_dataset(args.out, train, test, meta, force=args.force, figures=figs, tires=tires)
    elapsed = time.perf_counter() - t0
    table = summary_table(train, test)
    table["low_excitation"] = (100 * table["low_excitation"]).map("{:.1f} %".format)
    print(table.to_string(index=False))
    ends = _counts([r["end"] for r in meta["runs"]])
    print(f"runs ended: {ends}")
    print(f"wrote {args.out}/train.parquet ({len(train):,} rows), test.parquet "
          f"({len(test):,} rows), meta.json and the tire file(s) in {elapsed:.1f} s")


def _data_file(path: Path, split: str = "train") -> Path:
    if path.is_dir():
        for suffix in (".parquet", ".csv"):
            if (path / f"{split}{suffix}").exists():
                return path / f"{split}{suffix}"
        raise CLIError(f"{path}: no {split}.parquet or {split}.csv in this directory")
    return path


def _label_sigma(text: str | None):
    """``HIGH,LOW`` (the informative prior's sd at high and at low excitation) as a
    :class:`~models.priors.LabelSigma`; None gives the default."""
    from models.priors import LabelSigma

    if text is None:
        return LabelSigma()
    try:
        high, low = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--label-sigma takes HIGH,LOW (two numbers, e.g. 0.03,0.3), "
                         f"got {text!r}") from None
    return LabelSigma(high_excitation=high, low_excitation=low)


def _given_settings(args: argparse.Namespace) -> tuple[dict, dict, dict]:
    """The model, guide and training fields the user's flags set: those a recipe may set
    only where the flag was given (its default is None), the budget always."""
    from rfe_pyro.parts import parse_part

    model: dict = {"observe": tuple(s.strip() for s in args.observe.split(","))}
    guide: dict = {}
    for kind, spec in (("prior", model), ("likelihood", model), ("decoder", model),
                       ("guide", guide)):
        if getattr(args, kind) is not None:
            spec[kind], spec[f"{kind}_args"] = parse_part(getattr(args, kind))
    if args.hidden is not None:
        model["hidden"] = tuple(args.hidden)
    if args.guide_hidden is not None or args.hidden is not None:
        # --hidden sizes both networks unless --guide-hidden sizes the encoder
        guide["hidden"] = tuple(args.guide_hidden or args.hidden)
    if args.label_sigma is not None:
        model["label_sigma"] = _label_sigma(args.label_sigma)
    if args.paper_guide:
        guide["label_update"] = False
    train = {k: getattr(args, k) for k in ("labelled_fraction", "supervised_weight", "cut",
                                           "validate_on", "guide_fit", "guide_states", "warm_start",
                                           "reverse_kl", "guide_start", "guide_restarts")
             if getattr(args, k) is not None}
    if args.guide_steps is not None:
        train["guide_steps"] = args.guide_steps
    train.update(steps=args.steps, batch_size=args.batch_size, lr=args.lr, elbo=args.elbo,
                 num_particles=args.particles, seed=args.seed, progress=not args.quiet,
                 patience=args.patience, checkpoint_every=args.checkpoint_every)
    return model, guide, train


def _cmd_train(args: argparse.Namespace) -> None:
    from models import DECODERS
    from rfe_pyro.data.io import load_table, parse_column_map
    from rfe_pyro.data.outputs import check_target
    from rfe_pyro.inference.recipes import RECIPES
    from rfe_pyro.inference.workflow import resume_run, train_run
    from rfe_pyro.physics.tir import default_tire_path, read_tir

    _threads(1)  # tiny networks: one intra-op thread is fastest, also on a busy machine
    if args.workers is not None and args.workers < 1:
        raise CLIError(f"rfe train: --workers must be >= 1, got {args.workers}")
    if args.resume is not None:
        if args.data is not None or args.out is not None:
            raise CLIError("rfe train --resume RUN takes no DATA or --out: the checkpoint "
                           "knows them")
        run = resume_run(args.resume, workers=_refit_workers(args.workers, None))
        _print_trained(run, args.resume)
        return
    if args.data is None or args.out is None:
        raise CLIError("rfe train: give DATA and --out RUN (or --resume RUN)")
    check_target(args.out, "run", args.force)
    src = _data_file(args.data)
    columns = parse_column_map(args.columns)
    recipe = RECIPES[args.recipe]
    try:
        mspec, gspec, tcfg = recipe.specs(*_given_settings(args))
    except ValueError as exc:
        hint = (f" (--recipe {args.recipe} set the others: give a flag to change one, or "
                "start from --recipe paper)" if args.recipe != "paper" else "")
        raise CLIError(f"rfe train: {exc}{hint}") from None
    require = ("kappa", "alpha", "Fz", *mspec.observe, "mu")
    df = load_table(src, columns=columns, require=require, alpha_unit=args.alpha_unit)
    needs_tire = "tire" in DECODERS.entry(mspec.decoder).parameters()
    tire = read_tir(args.tire or default_tire_path()) if needs_tire else None
    try:
        run = train_run(df, args.out, mspec, gspec, tcfg, tire=tire,
                        baseline=not args.no_baseline, force=args.force, data_file=src,
                        data_info={"columns": columns, "alpha_unit": args.alpha_unit},
                        workers=_refit_workers(args.workers, tcfg))
    except ValueError as exc:
        raise CLIError(f"rfe train: {exc}") from None
    _print_trained(run, args.out)


def _refit_workers(given: int | None, config) -> int:
    """Processes for the guide's refit starts: ``given``, or, where the refit has more than
    one start (``config`` None: a resumed run's, unknown here), the cores other processes
    leave free (the same bytes either way)."""
    import os

    if given is not None:
        return given
    if config is not None and config.guide_start != "both" and config.guide_restarts == 1:
        return 1
    from rfe_pyro.cli.threads import choose_threads, cores_busy_elsewhere

    return choose_threads(os.cpu_count() or 1, cores_busy_elsewhere())


def _warn_unconverged(what: str, watched: str, fix: str, conv: dict) -> None:
    """One stderr line when a fit's convergence report (from
    ``rfe_pyro.inference.svi.judge_curve``) says it was cut short: its figures are not those
    of a finished fit."""
    if not conv or conv["converged"]:
        return
    slope = conv.get("val_slope_per_1000_steps")
    change = ("too few validation checks to tell" if slope is None else
              f"{watched} changing by {slope:.3g} nats/row per 1000 steps")
    print(f"warning: {what}NOT converged ({conv['reason']}; {change}); {fix} before trusting "
          "the estimates", file=sys.stderr)


def _print_trained(run, out: Path) -> None:
    h, m, g = run.history, run.config["model"], run.config["guide"]
    from rfe_pyro.evaluation.report import population_fit_clause
    from rfe_pyro.inference.svi import kept_val

    best = kept_val(h)
    refit = h.get("guide_fit") or {}
    # history's seconds count the whole fit; the first phase's are what the refit leaves
    first_s = h["seconds"] - refit.get("seconds", 0.0)
    print(f"trained {m['decoder']} decoder, {m['prior']} prior, {m['likelihood']} "
          f"likelihood, {g['guide']} guide on {run.config['data']['rows']:,} rows: "
          f"{h['steps_run']} steps in {first_s:.0f} s, best validation -ELBO "
          f"{best:.3f} nats/row at step {h['best_step']}"
          f"{' (early stop)' if h['stopped_early'] else ''}")
    cal = h.get("prior_calibration") or {}
    if cal:
        print(f"then the prior's population weight fitted to "
              f"{population_fit_clause(cal, rows=True)}: "
              f"w = {cal['population_weight']:.3f} (their -log p(mu) "
              f"{cal['held_out_nll_state_only']:.3f} -> {cal['held_out_nll']:.3f} nats/row)")
    if refit:
        best_ce = kept_val(refit)
        drawn = run.config["train"].get("guide_fit") == "simulated"
        how = " on draws from its model" if drawn else ""
        both = run.config["train"].get("reverse_kl", 0.0)  # > 0 only on draws
        watched = f"cross-entropy + {both:g} x -ELBO" if both else "cross-entropy"
        starts = refit.get("starts") or []
        own_s = starts[refit["chosen"]]["seconds"] if starts else refit["seconds"]
        print(f"then the guide refitted to its model's exact posterior{how}"
              f"{' by the KL both ways' if both else ''}: "
              f"{refit['steps_run']} steps in {own_s:.0f} s, best validation "
              f"{watched} {best_ce:.3f} nats/row at step {refit['best_step']}")
        if starts:
            print(f"  of {len(starts)} starts, kept start {refit['chosen'] + 1} "
                  f"({starts[refit['chosen']]['start']}): their best "
                  + ", ".join(f"{st['start']} {st['best_val']:.3f}" for st in starts)
                  + f" in {refit['seconds']:.0f} s in all"
                  + (f" ({refit['workers']} processes side by side)"
                     if refit.get("workers", 1) > 1 else ""))
    if refit.get("envelope_check"):
        from rfe_pyro.inference.envelope_check import check_envelope

        passed, message = check_envelope(refit["envelope_check"])
        print(f"  {message}" if passed else f"warning: {message}",
              file=sys.stdout if passed else sys.stderr)
    _warn_unconverged("", "validation -ELBO", "train longer (--steps)",
                      h.get("convergence", {}))
    _warn_unconverged("the guide's refit ", "its validation", "give it more steps "
                      "(--guide-steps)", refit.get("convergence", {}))
    print(f"wrote {out}")


def _cmd_evaluate(args: argparse.Namespace) -> None:
    from rfe_pyro.data.io import parse_column_map
    from rfe_pyro.data.outputs import check_target
    from rfe_pyro.evaluation.evaluate import EvalConfig
    from rfe_pyro.evaluation.report import methods_table, table_ii
    from rfe_pyro.evaluation.workflow import evaluate_run, run_data
    from rfe_pyro.inference.workflow import load_run

    _threads(2)  # batched read-outs and quadrature gain from both cores, if they are free
    out = args.out if args.out is not None else args.run / "eval"
    try:
        cfg = EvalConfig(max_rows=args.max_rows, oracle=not args.no_oracle,
                         progress=not args.quiet)
    except ValueError as exc:
        raise CLIError(f"rfe evaluate: {exc}") from None
    run = load_run(args.run)
    check_target(out, "evaluation", args.force)
    columns = parse_column_map(args.columns) if args.columns else None
    data = run_data(run, args.data, columns, args.alpha_unit)
    section = ("trailer" if (data.meta or {}).get("scenario") == "trailer"
               else f"evaluation {args.run.absolute().name}")
    if args.results is not None:
        _check_file_target(args.results, "--results", args.force, section=section)
    ev, out, note = evaluate_run(args.run, data, cfg, out, force=args.force)
    if args.results is not None:
        _write_evaluation_section(args, section, out, ev.metrics)
    print(table_ii(ev.metrics))
    print()
    print(methods_table(ev.metrics))
    if note is not None and not args.no_oracle:
        print(f"(no oracle: {note})")
    print(f"wrote {out}/report.md, metrics.json and figures")


def _copy_figures(src: Path, page: Path, section: str) -> list[str]:
    """Copy src/*.png into the section's figure folder beside a results page, each
    atomically; returns the links relative to the page."""
    import shutil

    from rfe_pyro.data.validation import atomic_path

    folder = _figure_folder(section)
    img = page.parent / "img" / folder
    img.mkdir(parents=True, exist_ok=True)
    figs = sorted(src.glob("*.png"))
    for f in figs:
        with atomic_path(img / f.name) as tmp:
            shutil.copyfile(f, tmp)
    return [f"img/{folder}/{f.name}" for f in figs]


def _write_evaluation_section(args: argparse.Namespace, section: str, eval_dir: Path,
                              metrics: dict) -> None:
    from rfe_pyro.data.validation import write_section
    from rfe_pyro.evaluation.report import render_evaluation_section

    cmd = " ".join(["rfe evaluate", str(args.run), "--max-rows", str(args.max_rows),
                    *(["--out", str(args.out)] if args.out else []),
                    "--results", str(args.results)])
    links = _copy_figures(eval_dir, args.results, section)
    write_section(args.results, section,
                  render_evaluation_section(metrics, section, cmd, eval_dir, links))
    print(f"wrote the {section} section of {args.results}")


def _cmd_demo(args: argparse.Namespace) -> None:
    import json
    import time

    from rfe_pyro.data.outputs import building, check_target
    from rfe_pyro.inference.recipes import DEFAULT_RECIPE

    t0 = time.perf_counter()
    check_target(args.out, "demo", args.force)
    if args.results is not None:
        _check_file_target(args.results, "--results", args.force, section="demo")
    steps = args.steps or DEMO_STEPS[args.scale][0]
    guide_steps = args.guide_steps or DEMO_STEPS[args.scale][1]
    quiet = ["--quiet"] if args.quiet else []
    with building(args.out, "demo", args.force, command="rfe demo") as tmp, \
            _shown_as(tmp, args.out):
        data, run = tmp / "data", tmp / "run"
        print(f"[1/3] simulating the {args.scale} dataset into {args.out / 'data'}")
        if (rc := main(["simulate", "--out", str(data), "--scale", args.scale, "--seed",
                        str(args.seed), "--mu", args.mu, *quiet])) != 0:
            raise StepFailed("rfe demo: simulation failed", rc)
        print(f"[2/3] training rfe train's default recipe ({DEFAULT_RECIPE}; at most {steps} "
              f"SVI steps, {guide_steps} for the guide's refit, from one start: "
              f"--guide-start {DEMO_GUIDE_START}) into {args.out / 'run'}")
        if (rc := main(["train", str(data), "--out", str(run), "--steps", str(steps),
                        "--guide-steps", str(guide_steps), "--seed", str(args.seed),
                        "--guide-start", DEMO_GUIDE_START, *quiet])) != 0:
            raise StepFailed("rfe demo: training failed", rc)
        print("[3/3] evaluating against the oracle, discrete Bayes and the L2 baseline")
        if (rc := main(["evaluate", str(run), "--max-rows", str(args.max_rows), *quiet])) != 0:
            raise StepFailed("rfe demo: evaluation failed", rc)
    run = args.out / "run"
    metrics = json.loads((run / "eval" / "metrics.json").read_text())
    if args.results is not None:
        _write_results(args, run, metrics)
    print(f"demo done in {time.perf_counter() - t0:.0f} s; report: {run / 'eval' / 'report.md'}")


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
    links = _copy_figures(run / "eval", args.results, "demo")
    write_section(args.results, "demo", render_results(metrics, cmd, run / "eval", links))
    print(f"wrote the demo section of {args.results}")


def _cmd_reference(args: argparse.Namespace) -> None:
    from rfe_pyro.data.outputs import check_target
    from rfe_pyro.evaluation.workflow import run_data
    from rfe_pyro.inference.workflow import load_run
    from rfe_pyro.references.compare import ReferenceConfig
    from rfe_pyro.references.workflow import reference_run

    _threads(1)  # NUTS and per-row fits are sequential small work
    out = args.out if args.out is not None else args.run / "reference"
    sbc_range = _sbc_range_arg(args.sbc_range)
    run = load_run(args.run)
    check_target(out, "reference", args.force)
    # the run's folder and its parent: a study names its runs alike in every data folder
    here = args.run.absolute()
    section = f"reference {here.parent.name}/{here.name}"
    if args.results is not None:
        _check_file_target(args.results, "--results", args.force, section=section)
    for flag in ("sbc_replicates", "per_row_steps"):
        if getattr(args, flag) < 1:
            raise CLIError(f"--{flag.replace('_', '-')} {getattr(args, flag)}: give a count "
                           ">= 1")
    data = run_data(run, args.data, require_mu=False)
    try:
        if sbc_range == "labels":
            sbc_range = _training_label_range(data)
        cfg = ReferenceConfig(points=args.points, chains=args.chains, warmup=args.warmup,
                              draws=args.draws, seed=args.seed, progress=not args.quiet,
                              nuts=args.nuts, workers=args.workers, sbc_range=sbc_range,
                              sbc_replicates=args.sbc_replicates,
                              per_row_steps=args.per_row_steps)
    except ValueError as exc:
        raise CLIError(f"rfe reference: {exc}") from None
    m, out = reference_run(args.run, data.test, cfg, out_dir=out, force=args.force,
                           data_files=data.files)
    report = (out / "report.md").read_text()
    print(report.split("## ArviZ")[0])
    print(f"wrote {out}")
    if args.results is not None:
        from rfe_pyro.data.validation import write_section

        cmd = " ".join(["rfe reference", str(args.run), "--points", str(args.points),
                        "--nuts", args.nuts, *(["--out", str(args.out)] if args.out else []),
                        *(f"--{k} {v}" for k, v in (("chains", args.chains),
                                                     ("draws", args.draws))
                          if v is not None),
                        *(f"--{k} {v}" for k, v, d in (
                            ("warmup", args.warmup, ReferenceConfig.warmup),
                            ("seed", args.seed, 0),
                            ("sbc-replicates", args.sbc_replicates,
                             ReferenceConfig.sbc_replicates),
                            ("per-row-steps", args.per_row_steps,
                             ReferenceConfig.per_row_steps)) if v != d),
                        *(["--sbc-range", args.sbc_range] if args.sbc_range != "labels"
                          else []),
                        "--results", str(args.results)])
        links = _copy_figures(out, args.results, section)
        body = report.split("## Data")[0].replace("# VI vs NUTS vs exact",
                                                 f"## VI vs NUTS vs exact: run `{args.run}`", 1)
        write_section(args.results, section, "\n".join(
            [body.rstrip(), "", f"Written by `{cmd}`; the full report is `{out}/report.md`.",
             "", *[f"![{f}]({f})" for f in links], ""]))
        print(f"wrote the {section} section of {args.results}")


def _sbc_range_arg(text: str) -> str | tuple[float, float] | None:
    """--sbc-range: 'labels', 'prior' (None) or 'LO,HI'."""
    if text in ("labels", "prior"):
        return None if text == "prior" else "labels"
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise CLIError(f"--sbc-range {text!r}: give labels, prior or LOW,HIGH "
                       "(e.g. 0.1,1.0)") from None
    if not lo < hi:
        raise CLIError(f"--sbc-range {text!r}: LOW must be below HIGH")
    return (lo, hi)


def _training_label_range(data) -> tuple[float, float] | None:
    """The friction range of the run's training rows, or None (the whole prior) with a
    warning when the training table or its labels are not at hand."""
    from rfe_pyro.references.compare import label_range

    if data.train is None or "mu" not in data.train:
        print("rfe reference: no training labels at hand (--data without train rows); SBC "
              "draws mu from the whole prior", file=sys.stderr)
        return None
    return label_range(data.train["mu"].to_numpy())


def _threads(n: int) -> None:
    """Intra-op threads for this command's workload (set at its entry, never at import;
    more than one only as far as other processes leave cores free)."""
    from rfe_pyro.cli.threads import set_threads

    set_threads(n)


def _counts(items: list[str]) -> str:
    from collections import Counter

    return ", ".join(f"{k} {v}" for k, v in sorted(Counter(items).items()))


class _Help(argparse.HelpFormatter):
    """Shows a flag's default only where it has one (no "(default: None)")."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if ("%(default)" not in text and action.default not in (None, False, argparse.SUPPRESS)
                and action.option_strings):
            text += " (default: %(default)s)"
        return text


def _force(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--force", action="store_true",
                   help=f"replace an earlier {what} at that path (it stays intact until the "
                   "new one is complete); folders of other kinds are never touched")


def _quiet(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                   help="show tracebacks of errors")


def _add_tire(sub) -> None:
    from rfe_pyro.physics.tir import default_tire_path

    t = sub.add_parser("tire", help=COMMANDS["tire"],
                       description="Evaluate MF 6.1 (MFeval useMode 111) on a CSV of tire "
                       "states, or draw its classic curves.", formatter_class=_Help)
    t.add_argument("tir", nargs="?", type=Path, default=None,
                   help=f"tire property file (default: the shipped MF 6.1 sample tire, "
                   f"{default_tire_path().name})")
    t.add_argument("--inputs", type=Path, help="CSV with Fz_N,kappa,alpha_rad,gamma_rad,Vx_mps"
                   " and optional LMUX,LMUY (default 1)")
    t.add_argument("--out", type=Path, help="output CSV: the inputs plus Fx_N,Fy_N,Mz_Nm,mux,"
                   "muy and clamped (1 where an input was outside the tire file's range)")
    t.add_argument("--plot", type=Path, help="write the tire-curve figure here (.png, .pdf, "
                   ".svg, ...)")
    t.add_argument("--force", action="store_true",
                   help="replace existing --out and --plot files")
    t.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                   help="show tracebacks of errors")
    t.set_defaults(func=_cmd_tire)


def _add_simulate(sub) -> None:
    s = sub.add_parser("simulate", help=COMMANDS["simulate"],
                       description="Simulate the paper's handling maneuvers on roads of known "
                       "friction with a two-track vehicle and Magic Formula tires; write "
                       "train.parquet, test.parquet, meta.json, the tire file(s) and two "
                       "figures.", formatter_class=_Help)
    s.add_argument("--out", type=Path, required=True, help="dataset folder to write (new, "
                   "empty, or an earlier dataset with --force)")
    s.add_argument("--seed", type=int, default=0, help="random seed; one seed gives "
                   "byte-identical files")
    s.add_argument("--tire", type=Path, help="front (and rear) .tir file (default: the "
                   "shipped MF 6.1 sample tire)")
    s.add_argument("--tire-rear", type=Path, help="rear .tir file if different from --tire")
    s.add_argument("--scale", choices=("small", "paper"), default="paper",
                   help="paper: 129 runs split as in the paper; small: 17 runs for tests/demo")
    s.add_argument("--mu", choices=("discrete", "continuous"), default="discrete",
                   help="road friction: the 10 levels 0.1..1.0, or uniform on [0.1, 1.0]")
    s.add_argument("--rate", type=float, default=100.0, help="sample rate, Hz")
    s.add_argument("--scenario", choices=("maneuvers", "trailer"), default="maneuvers",
                   help="the paper's vehicle maneuvers, or a tire-test-trailer campaign like "
                   "its field tests: one tire, low-friction surfaces, fixed slip angles, "
                   "braking sweeps (--scale and --mu do not apply)")
    s.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    _force(s, "dataset")
    _quiet(s)
    s.set_defaults(func=_cmd_simulate)


def _recipes_say(get) -> str:
    """What each recipe sets for one flag, for its help: " (posterior: X; paper: Y)"."""
    from rfe_pyro.inference.recipes import RECIPES

    return " (" + "; ".join(f"{name}: {get(*r.specs())}" for name, r in RECIPES.items()) + ")"


def _add_train(sub) -> None:
    from guides import GUIDES
    from models import DECODERS, LIKELIHOODS, PRIORS
    from rfe_pyro.inference.recipes import DEFAULT_RECIPE, RECIPES
    from rfe_pyro.inference.svi import ADAPTIVE_EVERY, ELBOS, GUIDE_STARTS, GUIDE_STATES
    from rfe_pyro.parts import format_part
    from rfe_pyro.physics.tir import default_tire_path

    tr = sub.add_parser(
        "train", help=COMMANDS["train"],
        description="Learn p(F | mu, kappa, alpha, Fz) and q(mu | F, kappa, alpha, Fz) jointly "
        "by SVI, and the L2 baseline; write a run folder. A checkpoint is kept beside it while "
        "training; after an interruption, rfe train --resume RUN continues. Each part is "
        "NAME or NAME:arg=value,arg=value (e.g. --prior truncnormal:low=0,high=1.2).",
        formatter_class=_Help)
    tr.add_argument("data", type=Path, nargs="?", help="folder with train.parquet (rfe "
                    "simulate), or a Parquet/CSV file in the data schema")
    tr.add_argument("--out", type=Path, help="run folder to write (new, empty, or an earlier "
                    "run with --force)")
    tr.add_argument("--resume", type=Path, metavar="RUN", help="continue the interrupted "
                    "training of RUN from its last checkpoint (same result as uninterrupted)")
    tr.add_argument("--recipe", choices=tuple(RECIPES), default=DEFAULT_RECIPE,
                    help="the model, guide and use of the labels to start from; each flag "
                    "below replaces one of its values. " + "; ".join(
                        f"{k}: {r.summary}" for k, r in RECIPES.items()))
    tr.add_argument("--prior", metavar="NAME[:ARGS]",
                    help=f"prior on mu; registered: {PRIORS.describe()}" + _recipes_say(
                        lambda m, g, t: format_part(m.prior, m.prior_args)))
    tr.add_argument("--likelihood", metavar="NAME[:ARGS]",
                    help=f"force likelihood; registered: {LIKELIHOODS.describe()}" + _recipes_say(
                        lambda m, g, t: format_part(m.likelihood, m.likelihood_args)))
    tr.add_argument("--decoder", metavar="NAME[:ARGS]",
                    help=f"tire model: mlp (paper), mf (Magic Formula, learnable), hybrid (MF + "
                    f"MLP), brush (learnable brush model); registered: {DECODERS.describe()}"
                    + _recipes_say(lambda m, g, t: format_part(m.decoder, m.decoder_args)))
    tr.add_argument("--guide", metavar="NAME[:ARGS]",
                    help="amortized Normal (paper), bounded (TruncatedNormal; needs a bounded "
                    f"prior), per-row (non-amortized); registered: {GUIDES.describe()}"
                    + _recipes_say(lambda m, g, t: format_part(g.guide, g.guide_args)))
    tr.add_argument("--tire", type=Path, help="initial .tir for the mf and hybrid decoders "
                    f"(default: the shipped sample tire, {default_tire_path().name})")
    tr.add_argument("--labelled-fraction", type=float,
                    help="share of training rows with the informative prior N(mu_GT, sigma^2)"
                    + _recipes_say(lambda m, g, t: t.labelled_fraction))
    tr.add_argument("--observe", default="Fx,Fy", help="observed forces: Fx,Fy or Fx,Fy,Mz")
    tr.add_argument("--hidden", type=int, nargs="+", metavar="N",
                    help="hidden layer sizes of the decoder and, unless --guide-hidden is "
                    "given, the encoder" + _recipes_say(
                        lambda m, g, t: " ".join(map(str, m.hidden))))
    tr.add_argument("--guide-hidden", type=int, nargs="+", metavar="N",
                    help="hidden layer sizes of the encoder alone (else --hidden's)"
                    + _recipes_say(lambda m, g, t: " ".join(map(str, g.hidden))))
    tr.add_argument("--elbo", choices=ELBOS, default="meanfield",
                    help="TraceMeanField_ELBO (analytic KL, paper), Trace_ELBO, iwae "
                    "(the importance-weighted bound per row; use --particles > 1) "
                    "or rws (reweighted wake-sleep, per-row weights: the guide fits the "
                    "mass-covering KL; needs --particles > 1)")
    tr.add_argument("--particles", type=int, default=1, help="samples per row and step")
    tr.add_argument("--validate-on", choices=("objective", "unlabelled", "labelled"),
                    help="early stopping on the training objective of held-out runs, on "
                    "their unlabelled -ELBO only, or (--cut with --guide-fit exact or "
                    "simulated) on their labelled rows' objective: all the tire model learns "
                    "from under the cut" + _recipes_say(lambda m, g, t: t.validate_on))
    tr.add_argument("--steps", type=int, default=20000, help="maximum SVI steps")
    tr.add_argument("--guide-steps", type=int, metavar="N",
                    help="maximum steps of the guide's refit (--guide-fit exact or simulated; "
                    "default: --steps; unused without a refit)")
    tr.add_argument("--batch-size", type=int, default=1024, help="rows per SVI step")
    tr.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate")
    tr.add_argument("--seed", type=int, default=0, help="random seed; one seed gives "
                    "byte-identical weights")
    tr.add_argument("--checkpoint-every", type=int, default=1000,
                    help="SVI steps between checkpoints (for --resume)")
    tr.add_argument("--columns", help="column mapping for other names, e.g. kappa=SR,alpha=SA")
    tr.add_argument("--alpha-unit", choices=("rad", "deg"), default="rad",
                    help="unit of the slip-angle column")
    tr.add_argument("--label-sigma", metavar="HIGH,LOW",
                    help="sd of the informative prior N(mu_GT, sigma^2) at high and at low "
                    "excitation (wide where the forces say little; exact labels, as from "
                    "the simulator, allow 0.005,0.005)" + _recipes_say(
                        lambda m, g, t: f"{m.label_sigma.high_excitation:g},"
                        f"{m.label_sigma.low_excitation:g}"))
    tr.add_argument("--supervised-weight", type=float,
                    help="weight of the labelled term -log q(mu_GT | F) (Kingma et al. 2014)"
                    + _recipes_say(lambda m, g, t: f"{t.supervised_weight:g}"))
    tr.add_argument("--patience", type=int, default=8,
                    help="validation checks (every 250 steps) without improvement before "
                    "early stopping")
    tr.add_argument("--cut", action=argparse.BooleanOptionalAction,
                    help="cut feedback: the tire model learns from the labelled rows only, the "
                    "guide from every row's ELBO under that model (the latent keeps meaning "
                    "friction; q follows its model's posterior)"
                    + _recipes_say(lambda m, g, t: "--cut" if t.cut else "--no-cut"))
    tr.add_argument("--guide-fit", choices=("elbo", "exact", "simulated"),
                    help="with --cut, the guide's objective: every row's ELBO; or, the model "
                    "frozen, the mass-covering KL to its exact posterior on the training rows "
                    "(exact, 1-D quadrature) or on fresh draws from it at their states "
                    "(simulated: it generalizes to other runs)"
                    + _recipes_say(lambda m, g, t: t.guide_fit))
    tr.add_argument("--guide-states", choices=GUIDE_STATES,
                    help="with --guide-fit simulated, the states it draws at: the training "
                    "rows', or half of them recombined from the columns' marginals (states "
                    "other maneuvers reach; the minimum stays the model's posterior), mirrored "
                    "(recombined with random slip signs), envelope (half drawn evenly over "
                    "the rows' range of slips and loads) or adaptive (that half drawn where "
                    "the guide's KL to its model's posterior was largest, redrawn every "
                    f"{ADAPTIVE_EVERY} steps; not the default: neutral on six demo seeds' "
                    "held-out objective)"
                    + _recipes_say(lambda m, g, t: t.guide_states))
    tr.add_argument("--warm-start", action=argparse.BooleanOptionalAction,
                    help="with --guide-fit exact or simulated, whether the tire model's fit "
                    "also trains the guide by every row's ELBO before its refit (a warm "
                    "start; without it each of that fit's steps takes about 30 %% less time)"
                    + _recipes_say(lambda m, g, t: "--warm-start" if t.warm_start
                                   else "--no-warm-start"))
    tr.add_argument("--reverse-kl", type=float, metavar="W",
                    help="with --guide-fit simulated, the weight of the mode-seeking KL(q || p) "
                    "beside the mass-covering KL in the refit (one draw from q per row; 0: off): "
                    "it charges q for mass where the exact posterior has none"
                    + _recipes_say(lambda m, g, t: f"{t.reverse_kl:g}"))
    tr.add_argument("--guide-start", choices=GUIDE_STARTS,
                    help="where the guide's refit starts: the guide as the tire model's fit "
                    "left it (trained: the labelled rows' ELBO moves it), as it was built "
                    "(built, with --no-warm-start), or both, keeping the refit with the lower "
                    "held-out objective (one more refit)"
                    + _recipes_say(lambda m, g, t: t.guide_start))
    tr.add_argument("--guide-restarts", type=int, metavar="K",
                    help="with --guide-fit exact or simulated, refit the guide from K starts "
                    "(the guide --guide-start names, both with 'both', then K - 1 "
                    "re-initializations of the first under the seed) and "
                    "keep the one with the lowest held-out objective; each start costs one "
                    "refit" + _recipes_say(lambda m, g, t: str(t.guide_restarts)))
    tr.add_argument("--workers", type=int, metavar="N",
                    help="processes for the guide's refit starts side by side (--guide-start "
                    "both, --guide-restarts), the same bytes with any N (default: the cores "
                    "other processes leave free)")
    tr.add_argument("--paper-guide", action="store_true",
                    help="labelled rows use the plain amortized q (the paper) instead of q "
                    "updated in closed form by their informative prior")
    tr.add_argument("--no-baseline", action="store_true", help="skip the L2 baseline")
    _force(tr, "run")
    _quiet(tr)
    tr.set_defaults(func=_cmd_train)


def _add_evaluate(sub) -> None:
    ev = sub.add_parser("evaluate", help=COMMANDS["evaluate"],
                        description="Evaluate a run on test (and train) data: the paper's "
                        "measures, the L2 baseline and, for simulated data, the exact oracle "
                        "posteriors and discrete Bayes; writes RUN/eval/ (or --out).",
                        formatter_class=_Help)
    ev.add_argument("run", type=Path, help="run folder from rfe train")
    ev.add_argument("--data", type=Path, help="data folder (test.parquet, train.parquet, "
                    "meta.json) or one file to score as test (default: the data the run "
                    "records, checked by SHA-256)")
    ev.add_argument("--out", type=Path, help="evaluation folder to write (default: RUN/eval)")
    ev.add_argument("--max-rows", type=int, default=30000, help="rows scored per split")
    ev.add_argument("--no-oracle", action="store_true", help="skip the reference posteriors")
    ev.add_argument("--columns", help="column mapping, e.g. kappa=SR,alpha=SA (default: the "
                    "run's)")
    ev.add_argument("--alpha-unit", choices=("rad", "deg"),
                    help="unit of the slip-angle column (default: the run's)")
    ev.add_argument("--results", type=Path,
                    help="also write this evaluation's section of a results page "
                         "(docs/results.md; the trailer scenario's Figs. 7-9 and per-bin "
                         "table; other sections stay)")
    _force(ev, "evaluation")
    _quiet(ev)
    ev.set_defaults(func=_cmd_evaluate)


def _add_reference(sub) -> None:
    from rfe_pyro.references.compare import NUTS_DEFAULTS, NUTS_KINDS, ReferenceConfig

    per_row, other = NUTS_DEFAULTS["per-row"], NUTS_DEFAULTS["joint"]
    rf = sub.add_parser("reference", help=COMMANDS["reference"],
                        description="Reference posteriors on a subset of rows under the trained "
                        "model (NUTS, quadrature), compared with VI: agreement, gaps, PSIS, SBC; "
                        "writes RUN/reference/ (or --out).", formatter_class=_Help)
    rf.add_argument("run", type=Path, help="run folder from rfe train")
    rf.add_argument("--data", type=Path, help="data folder or file (default: the run's "
                    "recorded test data)")
    rf.add_argument("--out", type=Path, help="reference folder (default: RUN/reference)")
    rf.add_argument("--points", type=int, default=200, help="rows to compare")
    rf.add_argument("--chains", type=int, help=f"NUTS chains per row (default: {per_row[0]} "
                    f"for per-row, {other[0]} for per-row-pyro and joint)")
    rf.add_argument("--warmup", type=int, default=ReferenceConfig.warmup,
                    help="NUTS warm-up steps per chain")
    rf.add_argument("--draws", type=int, help=f"NUTS draws per chain (default: {per_row[1]} "
                    f"for per-row, {other[1]} for per-row-pyro and joint)")
    rf.add_argument("--seed", type=int, default=0, help="random seed")
    rf.add_argument("--nuts", choices=NUTS_KINDS, default="per-row",
                    help="NUTS on each row's posterior with its own adaptation: batched, "
                    "every chain of a block of rows side by side, blocks spread over "
                    "--workers processes (per-row), or Pyro's NUTS one row and chain at a "
                    "time (per-row-pyro, its cross-check, 30 times slower per row); or Pyro's "
                    "NUTS, one chain over all rows (joint)")
    rf.add_argument("--workers", type=int, default=2, help="processes for per-row NUTS")
    rf.add_argument("--sbc-replicates", type=int, default=ReferenceConfig.sbc_replicates,
                    help="SBC replicates, each a friction drawn from the prior and forces "
                         "from the model (fewer: a quicker, less sensitive SBC)")
    rf.add_argument("--per-row-steps", type=int, default=ReferenceConfig.per_row_steps,
                    help="optimizer steps of the per-row guide that splits the gap into "
                         "amortization and approximation")
    rf.add_argument("--sbc-range", default="labels", metavar="labels|prior|LOW,HIGH",
                    help="SBC draws mu from the model's prior restricted to the training "
                         "labels' range (labels), to LOW,HIGH, or from the whole prior, "
                         "whose tails reach friction never trained on")
    rf.add_argument("--results", type=Path,
                    help="also write this reference's section of a results page "
                         "(docs/results.md; other sections stay)")
    _force(rf, "reference")
    _quiet(rf)
    rf.set_defaults(func=_cmd_reference)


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


def _add_demo(sub) -> None:
    de = sub.add_parser("demo", help=COMMANDS["demo"],
                        description="The main job on the built-in default: simulate a dataset, "
                        "train the default model, evaluate it and print the Table II layout.",
                        formatter_class=_Help)
    de.add_argument("--out", type=Path, default=Path("runs/demo"), help="demo folder "
                    "(data/ and run/ inside)")
    de.add_argument("--scale", choices=("small", "paper"), default="small",
                    help="dataset scale (see rfe simulate)")
    de.add_argument("--mu", choices=("discrete", "continuous"), default="discrete",
                    help="road friction levels (see rfe simulate)")
    de.add_argument("--seed", type=int, default=0, help="random seed")
    de.add_argument("--steps", type=int, help="maximum SVI steps of the tire model's fit "
                    f"(default {DEMO_STEPS['small'][0]} small, {DEMO_STEPS['paper'][0]} paper)")
    de.add_argument("--guide-steps", type=int, metavar="N", help="maximum steps of the "
                    f"guide's refit (default {DEMO_STEPS['small'][1]} small, "
                    f"{DEMO_STEPS['paper'][1]} paper)")
    de.add_argument("--max-rows", type=int, default=20000, help="rows scored per split")
    de.add_argument("--results", type=Path,
                    help="also write the demo section of a results page (docs/results.md; "
                         "other sections, e.g. the study's, stay)")
    _force(de, "demo")
    _quiet(de)
    de.set_defaults(func=_cmd_demo)


#: each command and its line in `rfe --help`, in that order (the one home of those lines)
COMMANDS = {
    "tire": "evaluate a Magic Formula .tir file on a table, or plot it",
    "simulate": "simulate the maneuver dataset (paper Table I)",
    "train": "train the tire model and friction estimator by SVI",
    "evaluate": "score a trained run (Table II, references, figures)",
    "reference": "NUTS and exact posteriors vs the amortized VI",
    "demo": "simulate, train and evaluate in one go",
    "estimate": "friction on a measurement log: per sample and fused over time",
    "fusion-fit": "choose the fusion filter's settings on runs the estimator did not learn "
                  "from",
    "export": "the trained estimator as one TorchScript (.pt) or ONNX (.onnx) file",
}


def _adders() -> dict:
    from rfe_pyro.cli.field import add_estimate, add_export, add_fusion_fit

    def field(add):
        return lambda sub: add(sub, _Help, _force, _quiet)

    return {"tire": _add_tire, "simulate": _add_simulate, "train": _add_train,
            "evaluate": _add_evaluate, "reference": _add_reference, "demo": _add_demo,
            "estimate": field(add_estimate), "fusion-fit": field(add_fusion_fit),
            "export": field(add_export)}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``rfe`` parser, every command's options built; with ``command``, that command's
    alone, the others listed by their line only: what a command's options need (the
    registry's parts import torch and Pyro, `rfe reference`'s defaults ArviZ) is imported
    only for the command run, so `rfe --help` answers in a fraction of a second."""
    p = argparse.ArgumentParser(prog="rfe", description="Road friction estimation on Pyro.",
                                formatter_class=_Help)
    p.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    adders = _adders()
    for name, line in COMMANDS.items():
        if command is None or name == command:
            adders[name](sub)
        else:
            sub.add_parser(name, help=line)
    return p


def _command_in(argv: Sequence[str]) -> str:
    """The command ``argv`` names (its first word that is not an option: ``rfe`` itself has
    flags only), or "" where it names none (``rfe --help``) or an unknown one: then every
    command is listed by its line only and argparse answers."""
    word = next((a for a in argv if not a.startswith("-")), "")
    return word if word in COMMANDS else ""


#: exit code for a user's mistake (as argparse uses), an interrupt (128 + SIGINT) and a
#: closed output pipe (128 + SIGPIPE)
EXIT_USAGE, EXIT_INTERRUPT, EXIT_PIPE = 2, 130, 141


def _user_errors() -> tuple[type[BaseException], ...]:
    from rfe_pyro.data.outputs import OutputError
    from rfe_pyro.data.validation import DataError
    from rfe_pyro.inference.runs import CheckpointError
    from rfe_pyro.physics.tir import TirError

    return CLIError, TirError, DataError, CheckpointError, OutputError


def _resume_hint(args: argparse.Namespace) -> str:
    from rfe_pyro.inference.workflow import checkpoint_dir

    run = getattr(args, "resume", None) or getattr(args, "out", None)
    if args.command != "train" or run is None:
        return ""
    if not (checkpoint_dir(run) / "checkpoint.pt").is_file():
        return " (no checkpoint was reached yet)"
    return f" (continue with: rfe train --resume {run})"


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; a user's mistake prints one line and returns 2, a diverged fit 1,
    Ctrl-C 130; tracebacks only with ``--debug``."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(_command_in(argv)).parse_args(argv)
    from rfe_pyro.inference.svi import TrainingError

    try:
        if args.command == "tire" and args.tir is None:
            from rfe_pyro.physics.tir import default_tire_path

            args.tir = default_tire_path()
        args.func(args)
    except _user_errors() as exc:
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except TrainingError as exc:
        if args.debug:
            raise
        print(f"error: {exc}; nothing was written", file=sys.stderr)
        return 1
    except StepFailed as exc:  # the step printed its own error; the demo left nothing
        print(f"error: {exc}; nothing was written", file=sys.stderr)
        return exc.code
    except BrokenPipeError:
        # the reader of stdout left (`rfe ... | head`): the outputs are complete; stop quietly
        # and keep Python's exit flush from raising on the closed pipe (the docs' recipe)
        import os

        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except (AttributeError, OSError, ValueError):
            pass
        return EXIT_PIPE
    except KeyboardInterrupt:
        if args.debug:
            raise
        print(f"interrupted: rfe {args.command} stopped; nothing was replaced"
              + _resume_hint(args), file=sys.stderr)
        return EXIT_INTERRUPT
    except Exception as exc:  # noqa: BLE001 - a bug: one line here, the traceback with --debug
        if args.debug:
            raise
        print(f"internal error: {type(exc).__name__}: {exc} (rerun with --debug for the "
              "traceback, and please report it)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
