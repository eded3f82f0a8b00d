"""``rfe estimate`` and ``rfe export``: a trained estimator on measurement logs and in
deployment. Registered by :func:`rfe_pyro.cli.build_parser`."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

__all__ = ["add_estimate"]

#: rows of the first sequence kept in memory for --plot
_PLOT_ROWS = 200_000


def _cmd_estimate(args: argparse.Namespace) -> None:
    from tqdm.auto import tqdm

    from rfe_pyro.cli import CLIError, _check_file_target, _figure_format, _threads
    from rfe_pyro.data.jsonio import json_dumps
    from rfe_pyro.inference.estimate import EstimateConfig, estimate_log
    from rfe_pyro.inference.fusion import FusionConfig
    from rfe_pyro.inference.workflow import load_run

    _threads(1)
    if not args.data.is_file():
        raise CLIError(f"--data {args.data}: no such file (a .parquet or .csv log)")
    if args.out.suffix.lower() not in (".parquet", ".csv"):
        raise CLIError(f"--out {args.out}: use a .parquet or .csv file name")
    if args.out.exists() and os.path.samefile(args.out, args.data):
        raise CLIError(f"--out {args.out}: is the input log; give another file name")
    _check_file_target(args.out, "--out", args.force)
    if args.plot is not None:
        _figure_format(args.plot, "--plot")
        _check_file_target(args.plot, "--plot", args.force)
    try:
        cfg = EstimateConfig(chunk_rows=args.chunk_rows, fuse=args.fuse,
                             alpha_unit=args.alpha_unit,
                             fusion=FusionConfig(drift=args.drift, hazard=args.hazard,
                                                 block=args.block))
    except ValueError as exc:
        raise CLIError(f"rfe estimate: {exc}") from None
    run = load_run(args.run)
    observe = tuple(run.config["model"]["observe"])
    kept: list = []
    bars: list = []  # started with the first chunk, so a refused log prints one line only

    def on_chunk(out) -> None:
        if not bars:
            bars.append(tqdm(unit=" rows", disable=args.quiet, desc="estimate"))
        bars[0].update(len(out))
        if args.plot is not None and sum(map(len, kept)) < _PLOT_ROWS:
            kept.append(_first_sequence(out, kept))

    try:
        summary = estimate_log(run.model, run.guide, args.data, args.out, observe, cfg,
                               on_chunk)
    finally:
        for bar in bars:
            bar.close()
    s = summary.to_dict()
    print(f"estimated {s['rows']:,} rows in {s['seconds']:.1f} s "
          f"({s['rows_per_second']:,.0f} rows/s); wrote {args.out}")
    if "mae" in s:
        line = f"against the log's mu: per sample MAE {s['mae']:.4f}, 90 % coverage " \
               f"{100 * s['coverage_90']:.1f} %"
        if "fused_mae" in s:
            line += (f"; fused MAE {s['fused_mae']:.4f}, 90 % coverage "
                     f"{100 * s['fused_coverage_90']:.1f} %")
        print(line)
    if args.plot is not None:
        import pandas as pd

        from rfe_pyro.data.validation import atomic_path
        from rfe_pyro.plots.field import plot_mu_over_time

        fig = plot_mu_over_time(pd.concat(kept, ignore_index=True).iloc[:_PLOT_ROWS],
                                title=f"{args.data.name}: first sequence")
        with atomic_path(args.plot) as tmp:
            fig.savefig(tmp, format=args.plot.suffix.lstrip(".").lower(), dpi=130)
        print(f"wrote {args.plot}")
    if args.summary is not None:
        args.summary.write_text(json_dumps(s) + "\n")


def _first_sequence(out, kept: list):
    """The rows of the log's first sequence (run and wheel) in this chunk."""
    first = kept[0].iloc[0] if kept and len(kept[0]) else out.iloc[0]
    mask = None
    for col in ("run_id", "wheel"):
        if col in out.columns:
            m = out[col] == first[col]
            mask = m if mask is None else mask & m
    return out if mask is None else out[mask]


def add_estimate(sub, help_class, force, quiet) -> None:
    from rfe_pyro.inference.estimate import FUSE_BY
    from rfe_pyro.inference.fusion import FusionConfig

    d = FusionConfig()
    es = sub.add_parser(
        "estimate", help="friction on a measurement log: per sample and fused over time",
        description="Run a trained estimator over every row of a log (CSV or Parquet in the "
        "schema: kappa, alpha [rad], Fz, Fx, Fy [N], optional t [s], run_id, wheel, mu), in "
        "chunks (bounded memory), and fuse the samples over time with a Bayesian filter on a "
        "grid (random walk with change points). Writes per row mu_mean, mu_sd, mu_q05/50/95, "
        "excitation and mu_fused_mean, mu_fused_sd, mu_fused_q05/50/95.",
        formatter_class=help_class)
    es.add_argument("run", type=Path, help="run folder from rfe train")
    es.add_argument("--data", type=Path, required=True, help="the log (.parquet or .csv)")
    es.add_argument("--out", type=Path, required=True, help="output file (.parquet or .csv)")
    es.add_argument("--fuse", choices=tuple(FUSE_BY), default="wheel",
                    help="one filter per run and wheel, per run (all wheels share the road), "
                    "or no fusion")
    es.add_argument("--drift", type=float, default=d.drift,
                    help="random-walk sd of mu per sqrt(second) between samples")
    es.add_argument("--hazard", type=float, default=d.hazard,
                    help="friction change points per second (jumps to a fresh prior draw)")
    es.add_argument("--block", type=int, default=d.block,
                    help="samples per process step of the filter")
    es.add_argument("--chunk-rows", type=int, default=65536, help="rows per chunk")
    es.add_argument("--alpha-unit", choices=("rad", "deg"), default="rad",
                    help="unit of the slip-angle column")
    es.add_argument("--plot", type=Path, help="figure of mu over time (first sequence)")
    es.add_argument("--summary", type=Path, help="write the summary (rows, speed, scores "
                    "against the log's mu) as JSON here")
    force(es, "output file")
    quiet(es)
    es.set_defaults(func=_cmd_estimate)
