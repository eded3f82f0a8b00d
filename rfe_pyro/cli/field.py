"""``rfe estimate`` and ``rfe export``: a trained estimator on measurement logs and in
deployment. Registered by :func:`rfe_pyro.cli.build_parser`."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

__all__ = ["add_estimate", "add_export"]

#: rows of the first sequence kept in memory for --plot
_PLOT_ROWS = 200_000


def _cmd_estimate(args: argparse.Namespace) -> None:
    from tqdm.auto import tqdm

    from rfe_pyro.cli import CLIError, _check_file_target, _figure_format, _threads
    from rfe_pyro.data.jsonio import json_dumps
    from rfe_pyro.data.validation import atomic_path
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
    if args.summary is not None:
        _check_file_target(args.summary, "--summary", args.force)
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

        from rfe_pyro.plots.field import plot_mu_over_time

        fig = plot_mu_over_time(pd.concat(kept, ignore_index=True).iloc[:_PLOT_ROWS],
                                title=f"{args.data.name}: first sequence")
        with atomic_path(args.plot) as tmp:
            fig.savefig(tmp, format=args.plot.suffix.lstrip(".").lower(), dpi=130)
        print(f"wrote {args.plot}")
    if args.summary is not None:
        with atomic_path(args.summary) as tmp:
            tmp.write_text(json_dumps(s) + "\n")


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


#: test rows on which an export is checked against the PyroModule it came from
_CHECK_ROWS = 20_000
#: the agreement an export must reach (absolute, on mu's mean, sd and quantiles)
EXPORT_TOLERANCE = 1e-6


def _cmd_export(args: argparse.Namespace) -> None:
    import hashlib

    import torch

    from rfe_pyro._version import __version__
    from rfe_pyro.cli import CLIError, _check_file_target, _threads
    from rfe_pyro.data.schema import STATE_COLUMNS
    from rfe_pyro.data.tensors import TireData
    from rfe_pyro.data.validation import atomic_path
    from rfe_pyro.evaluation.workflow import run_data
    from rfe_pyro.inference.export import (
        OUTPUTS,
        PosteriorSummary,
        export_onnx,
        export_torchscript,
    )
    from rfe_pyro.inference.workflow import load_run

    _threads(1)
    fmt = {".pt": "torchscript", ".onnx": "onnx"}.get(args.out.suffix.lower())
    if fmt is None:
        raise CLIError(f"--out {args.out}: use a .pt file (TorchScript) or .onnx (ONNX)")
    _check_file_target(args.out, "--out", args.force)
    if fmt == "onnx":
        try:
            import onnx  # noqa: F401
            import onnxruntime  # noqa: F401
        except ImportError:
            raise CLIError("--out .onnx needs onnx and onnxruntime (pip install -c "
                           "constraints.txt -e '.[export]'); or export TorchScript (.pt)"
                           ) from None
    run = load_run(args.run)
    observe = tuple(run.config["model"]["observe"])
    rows = run_data(run, require_mu=False).test.iloc[:_CHECK_ROWS]
    data = TireData.from_frame(rows, observe)
    meta = {"format": fmt, "rfe_pyro": __version__, "run": str(args.run.absolute()),
            "guide": run.config["guide"]["guide"], "inputs": list(STATE_COLUMNS),
            "forces": list(observe), "outputs": list(OUTPUTS),
            "guide_sha256": hashlib.sha256((args.run / "guide.pt").read_bytes()).hexdigest(),
            "units": "inputs: kappa [-], alpha [rad], Fz [N]; forces [N]"}
    with atomic_path(args.out) as tmp:
        try:
            if fmt == "torchscript":
                export_torchscript(run.guide, tmp, data.inputs[:256], data.obs[:256], meta)
            else:
                export_onnx(run.guide, tmp, data.inputs[:256], data.obs[:256], meta)
        except ValueError as exc:
            raise CLIError(f"rfe export: {exc}") from None
        got = _run_export(tmp, fmt, data)
        with torch.no_grad():
            want = PosteriorSummary(run.guide).eval()(data.inputs, data.obs).double().numpy()
        diff = float(abs(got - want).max())
        if not diff <= EXPORT_TOLERANCE:
            raise RuntimeError(f"the exported estimator differs from the run's by {diff:.3g} "
                               f"(more than {EXPORT_TOLERANCE:g}) on its test rows")
    print(f"wrote {args.out} ({fmt}; {args.out.stat().st_size / 1024:.0f} KiB): largest "
          f"difference to the run's posterior on {len(data):,} test rows {diff:.2g}")


def _run_export(path: Path, fmt: str, data):
    import numpy as np

    if fmt == "torchscript":
        import torch

        from rfe_pyro.inference.export import load_exported

        module, _ = load_exported(path)
        with torch.no_grad():
            return module(data.inputs, data.obs).double().numpy()
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return np.asarray(sess.run(None, {"inputs": data.inputs.numpy(),
                                      "forces": data.obs.numpy()})[0], dtype=np.float64)


def add_export(sub, help_class, force, quiet) -> None:
    ex = sub.add_parser(
        "export", help="the trained estimator as one TorchScript (.pt) or ONNX (.onnx) file",
        description="Export the amortized friction estimator with its normalizer and "
        "metadata: forward(inputs [kappa, alpha rad, Fz N], forces [N]) -> [mu_mean, mu_sd, "
        "mu_q05, mu_q50, mu_q95]. Loading needs only torch (or onnxruntime). The export is "
        "checked against the run on its test rows before it is written.",
        formatter_class=help_class)
    ex.add_argument("run", type=Path, help="run folder from rfe train")
    ex.add_argument("--out", type=Path, required=True,
                    help="file to write: .pt (TorchScript) or .onnx (ONNX, Normal guide)")
    force(ex, "export")
    quiet(ex)
    ex.set_defaults(func=_cmd_export)
