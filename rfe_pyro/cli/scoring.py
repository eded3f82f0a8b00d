"""``rfe evaluate`` (the paper's measures, the oracle and the baselines) and ``rfe reference``
(NUTS and exact posteriors against the amortized VI), each with its results-page section."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rfe_pyro.cli.common import (
    COMMANDS,
    NEGATED_COLUMN,
    CLIError,
    Help,
    add_force,
    add_quiet,
    check_file_target,
    copy_figures,
    seed_number,
    use_threads,
)

__all__ = ["add_evaluate", "add_reference"]


def _cmd_evaluate(args: argparse.Namespace) -> None:
    from rfe_pyro.data.io import parse_column_map
    from rfe_pyro.data.outputs import check_target
    from rfe_pyro.evaluation.evaluate import EvalConfig
    from rfe_pyro.evaluation.report import (
        few_scored_text,
        methods_table,
        table_ii,
        training_rows_text,
    )
    from rfe_pyro.evaluation.workflow import evaluate_run, run_data
    from rfe_pyro.inference.workflow import load_run

    use_threads(2)  # batched read-outs and quadrature gain from both cores, if they are free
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
    _warn_unmapped_runs(data.test, args.data)
    section = ("trailer" if (data.meta or {}).get("scenario") == "trailer"
               else f"evaluation {args.run.absolute().name}")
    if args.results is not None:
        check_file_target(args.results, "--results", args.force, section=section)
    given = _given_references(args.references)
    ev, out, note = evaluate_run(args.run, data, cfg, out, force=args.force, references=given)
    if args.results is not None:
        _write_evaluation_section(args, section, out, ev.metrics)
    print(table_ii(ev.metrics))
    print()
    print(methods_table(ev.metrics))
    if note is not None and not args.no_oracle:
        print(f"(no oracle: {note})")
    print(f"wrote {out}/report.md, metrics.json and figures")
    if seen := ev.metrics.get("training_rows_scored"):
        print(f"warning: {training_rows_text(seen)}", file=sys.stderr)
    if few := ev.metrics.get("few_scored"):
        print(f"warning: {few_scored_text(few)}", file=sys.stderr)
    if args.references is not None:
        said = _kept_references(args.references, given, ev.references)
        print(said, file=sys.stderr if said.startswith("warning:") else sys.stdout)


def _warn_unmapped_runs(test, given) -> None:
    """One line where the scored rows lack ``run_id`` but have a column like it: the
    evaluation counts runs by it (its warning of few runs, the runs' bootstrap)."""
    from rfe_pyro.data.validation import unmapped_look_alikes

    if not (alike := unmapped_look_alikes(test.columns, ("run_id",))):
        return
    print(f"warning: {given}: the rows have no run_id column, but {alike['run_id']!r} looks "
          f"like one and was not read as it (the evaluation counts runs by it); map it with "
          f"--columns run_id={alike['run_id']}", file=sys.stderr)


def _given_references(path: Path | None):
    """The references in ``--references FILE`` when it exists (a refusal for a file of
    another kind), else None after checking that FILE can be written."""
    from rfe_pyro.evaluation.references import load_references

    if path is None:
        return None
    if path.is_dir():
        raise CLIError(f"--references {path}: is a folder; give a file name, e.g. "
                       f"{path / 'references.npz'}")
    if path.exists():
        return load_references(path)
    check_file_target(path, "--references", False)
    return None


def _kept_references(path: Path, given, used) -> str:
    """Write the references just computed to ``path`` when it held none; say what
    ``--references`` did."""
    from rfe_pyro.evaluation.references import save_references

    if used is None:
        return f"(--references {path}: no references were scored, nothing kept)"
    if used is given:
        return f"reused the references in {path}"
    if given is not None:
        return (f"{path} holds the references of other rows or settings: these were "
                f"computed anew and {path} is left as it was")
    try:
        written = save_references(used, path)
    except OSError as exc:  # the evaluation stands; only the file for later ones is missing
        return f"warning: the references were not kept in {path} ({exc.strerror or exc})"
    if written:
        return f"wrote the references to {path} (for later evaluations of the same rows)"
    return f"{path} was written meanwhile by another evaluation: left as it is"


def _write_evaluation_section(args: argparse.Namespace, section: str, eval_dir: Path,
                              metrics: dict) -> None:
    from rfe_pyro.data.validation import write_section
    from rfe_pyro.evaluation.report import render_evaluation_section

    cmd = " ".join(["rfe evaluate", str(args.run), "--max-rows", str(args.max_rows),
                    *(["--out", str(args.out)] if args.out else []),
                    "--results", str(args.results)])
    links = copy_figures(eval_dir, args.results, section)
    write_section(args.results, section,
                  render_evaluation_section(metrics, section, cmd, eval_dir, links))
    print(f"wrote the {section} section of {args.results}")


def _cmd_reference(args: argparse.Namespace) -> None:
    from rfe_pyro.data.outputs import check_target
    from rfe_pyro.evaluation.workflow import run_data
    from rfe_pyro.inference.workflow import load_run
    from rfe_pyro.references.compare import SBC_MIN_REPLICATES, ReferenceConfig
    from rfe_pyro.references.workflow import reference_run

    use_threads(1)  # NUTS and per-row fits are sequential small work
    out = args.out if args.out is not None else args.run / "reference"
    sbc_range = _sbc_range_arg(args.sbc_range)
    run = load_run(args.run)
    check_target(out, "reference", args.force)
    # the run's folder and its parent: a study names its runs alike in every data folder
    here = args.run.absolute()
    section = f"reference {here.parent.name}/{here.name}"
    if args.results is not None:
        check_file_target(args.results, "--results", args.force, section=section)
    for flag, least in (("sbc_replicates", SBC_MIN_REPLICATES), ("per_row_steps", 1)):
        if getattr(args, flag) < least:
            raise CLIError(f"--{flag.replace('_', '-')} {getattr(args, flag)}: give a count "
                           f">= {least}" + (" (two replicates per bin of SBC by truth)"
                                            if least > 1 else ""))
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
        links = copy_figures(out, args.results, section)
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


def add_evaluate(sub) -> None:
    ev = sub.add_parser("evaluate", help=COMMANDS["evaluate"],
                        description="Evaluate a run on test (and train) data: the paper's "
                        "measures, the L2 baseline and, for simulated data, the exact oracle "
                        "posteriors and discrete Bayes; writes RUN/eval/ (or --out).",
                        formatter_class=Help)
    ev.add_argument("run", type=Path, help="run folder from rfe train")
    ev.add_argument("--data", type=Path, help="data folder (test.parquet, train.parquet, "
                    "meta.json) or one file to score as test (default: the data the run "
                    "records, checked by SHA-256)")
    ev.add_argument("--out", type=Path, help="evaluation folder to write (default: RUN/eval)")
    ev.add_argument("--max-rows", type=int, default=30000, help="rows scored per split")
    ev.add_argument("--no-oracle", action="store_true", help="skip the reference posteriors")
    ev.add_argument("--references", type=Path, metavar="FILE",
                    help="the reference posteriors on the scored test rows, kept in FILE "
                    "(.npz): reused when FILE holds these rows' (another run evaluated on "
                    "the same data and settings), else computed and written there if FILE "
                    "is new; a FILE of other rows or settings is left as it is")
    ev.add_argument("--columns", help="column mapping, e.g. kappa=SR,alpha=SA (default: the "
                    f"run's){NEGATED_COLUMN}")
    ev.add_argument("--alpha-unit", choices=("rad", "deg"),
                    help="unit of the slip-angle column (default: the run's)")
    ev.add_argument("--results", type=Path,
                    help="also write this evaluation's section of a results page "
                         "(docs/results.md; the trailer scenario's Figs. 7-9 and per-bin "
                         "table; other sections stay)")
    add_force(ev, "evaluation")
    add_quiet(ev)
    ev.set_defaults(func=_cmd_evaluate)


def add_reference(sub) -> None:
    from rfe_pyro.references.compare import NUTS_DEFAULTS, NUTS_KINDS, ReferenceConfig

    per_row, other = NUTS_DEFAULTS["per-row"], NUTS_DEFAULTS["joint"]
    rf = sub.add_parser("reference", help=COMMANDS["reference"],
                        description="Reference posteriors on a subset of rows under the trained "
                        "model (NUTS, quadrature), compared with VI: agreement, gaps, PSIS, SBC; "
                        "writes RUN/reference/ (or --out).", formatter_class=Help)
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
    rf.add_argument("--seed", type=seed_number, default=0, help="random seed")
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
    add_force(rf, "reference")
    add_quiet(rf)
    rf.set_defaults(func=_cmd_reference)
