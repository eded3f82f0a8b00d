"""``rfe tire`` (a Magic Formula .tir file on a table, or its curves) and ``rfe simulate``
(the maneuver dataset with ground truth)."""

from __future__ import annotations

import argparse
from pathlib import Path

from rfe_pyro.cli.common import (
    COMMANDS,
    CLIError,
    Help,
    add_force,
    add_quiet,
    check_file_target,
    figure_format,
    finite,
    seed_number,
)

__all__ = ["add_tire", "add_simulate"]


def _cmd_tire(args: argparse.Namespace) -> None:
    from rfe_pyro.data.csvfiles import read_csv_strict
    from rfe_pyro.data.validation import atomic_path
    from rfe_pyro.physics.tir import read_tir
    from rfe_pyro.physics.tire_table import evaluate_table

    if args.inputs is None and args.plot is None:
        raise CLIError("rfe tire: give --inputs IN.csv --out OUT.csv, or --plot OUT.png")
    if args.inputs is not None and args.out is None:
        raise CLIError("rfe tire: --inputs needs --out OUT.csv")
    if args.out is not None:
        check_file_target(args.out, "--out", args.force)
    fmt = None
    if args.plot is not None:
        check_file_target(args.plot, "--plot", args.force)
        fmt = figure_format(args.plot, "--plot")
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


def _counts(items: list[str]) -> str:
    from collections import Counter

    return ", ".join(f"{k} {v}" for k, v in sorted(Counter(items).items()))


def add_tire(sub) -> None:
    from rfe_pyro.physics.tir import default_tire_path

    t = sub.add_parser("tire", help=COMMANDS["tire"],
                       description="Evaluate MF 6.1 (MFeval useMode 111) on a CSV of tire "
                       "states, or draw its classic curves.", formatter_class=Help)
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


def add_simulate(sub) -> None:
    s = sub.add_parser("simulate", help=COMMANDS["simulate"],
                       description="Simulate the paper's handling maneuvers on roads of known "
                       "friction with a two-track vehicle and Magic Formula tires; write "
                       "train.parquet, test.parquet, meta.json, the tire file(s) and two "
                       "figures.", formatter_class=Help)
    s.add_argument("--out", type=Path, required=True, help="dataset folder to write (new, "
                   "empty, or an earlier dataset with --force)")
    s.add_argument("--seed", type=seed_number, default=0, help="random seed; one seed gives "
                   "byte-identical files")
    s.add_argument("--tire", type=Path, help="front (and rear) .tir file (default: the "
                   "shipped MF 6.1 sample tire)")
    s.add_argument("--tire-rear", type=Path, help="rear .tir file if different from --tire")
    s.add_argument("--scale", choices=("small", "paper"), default="paper",
                   help="paper: 129 runs split as in the paper; small: 17 runs for tests/demo")
    s.add_argument("--mu", choices=("discrete", "continuous"), default="discrete",
                   help="road friction: the 10 levels 0.1..1.0, or uniform on [0.1, 1.0]")
    s.add_argument("--rate", type=finite, default=100.0, help="sample rate, Hz")
    s.add_argument("--scenario", choices=("maneuvers", "trailer"), default="maneuvers",
                   help="the paper's vehicle maneuvers, or a tire-test-trailer campaign like "
                   "its field tests: one tire, low-friction surfaces, fixed slip angles, "
                   "braking sweeps (--scale and --mu do not apply)")
    s.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    add_force(s, "dataset")
    add_quiet(s)
    s.set_defaults(func=_cmd_simulate)
