"""``rfe estimate`` and ``rfe export``: a trained estimator on measurement logs and in
deployment. Registered by :func:`rfe_pyro.cli.build_parser`."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from contextlib import ExitStack, closing
from dataclasses import replace
from pathlib import Path

from rfe_pyro.cli.common import (
    COMMANDS,
    NEGATED_COLUMN,
    CLIError,
    Help,
    add_force,
    add_quiet,
    add_wheel_flags,
    check_file_target,
    figure_format,
    finite,
    use_threads,
    wheel_columns_of,
)

__all__ = ["add_estimate", "add_export", "add_fusion_fit"]

#: rows of the first sequence kept in memory for --plot
_PLOT_ROWS = 200_000
#: the filter's settings a flag of rfe estimate can set (over --fusion's)
_FILTER_FLAGS = ("drift", "hazard", "temper", "floor", "block")
#: the run's files whose hashes name it in a fusion fit (the estimator it was fitted for)
_RUN_IDENTITY = ("model.pt", "guide.pt")


def _run_identity(run: Path) -> dict[str, str]:

    try:
        files = json.loads((run / "manifest.json").read_text())["files"]
        return {name: files[name]["sha256"] for name in _RUN_IDENTITY}
    except (OSError, ValueError, KeyError, TypeError):
        raise CLIError(f"{run}: not a run folder (no readable manifest.json with model.pt and "
                       "guide.pt); give a folder written by rfe train") from None


def _fitted_fusion(path: Path, run: Path, fuse: str | None):
    """The chosen settings of ``rfe fusion-fit``'s file and the fusion they were fitted for
    (``fuse``: the one asked for, None for the fit's own), refused when it is not one, was
    fitted for another run or for another fusion (its settings are only honest for the
    estimator and the filter they were fitted with: a filter per vehicle fuses four wheels'
    samples, so its temper is chosen for four times the evidence of a wheel's)."""
    from rfe_pyro.inference.fusion import FILTER_VERSION
    from rfe_pyro.inference.fusion_fit import FusionFit

    try:
        d = json.loads(path.read_text())
        fit = FusionFit.from_dict(d)
    except OSError as exc:
        raise CLIError(f"--fusion {path}: cannot read it ({exc.strerror})") from None
    except (ValueError, KeyError, TypeError):
        raise CLIError(f"--fusion {path}: not a fusion fit; write one with rfe fusion-fit "
                       f"{run} --out {path.name}") from None
    if d.get("run_files") != _run_identity(run):
        raise CLIError(f"--fusion {path}: was fitted for another estimator than {run} "
                       f"(run {d.get('run', '?')}); fit it for this one with rfe fusion-fit "
                       f"{run}")
    if d.get("filter") != FILTER_VERSION:
        # its drift and hazard were chosen for a filter that processed one sample's step per
        # block (a wheel's one in eight): this filter would forget eight times as fast
        raise CLIError(f"--fusion {path}: was fitted for the filter before stop 56, whose "
                       "process step left out the time within a block, so its drift and "
                       "hazard mean other rates here; fit it again with rfe fusion-fit "
                       f"{run} --fuse {d.get('fuse', 'wheel')} --out {path.name}")
    fitted = d.get("fuse", "wheel")  # every fit has recorded it (fusion-fit's default wheel)
    if fuse == "none":
        raise CLIError(f"--fusion {path}: with --fuse none nothing is fused; leave --fuse out "
                       f"to fuse with the fit's settings (--fuse {fitted})")
    if fuse is not None and fuse != fitted:
        raise CLIError(f"--fusion {path}: its settings were fitted with --fuse {fitted}, and "
                       f"this estimate asks for --fuse {fuse}; leave --fuse out (the fit's "
                       f"own is the default), or fit the fusion with rfe fusion-fit {run} "
                       f"--fuse {fuse}")
    return fit.best, fitted


def _cmd_estimate(args: argparse.Namespace) -> None:
    from rfe_pyro.data.io import parse_column_map
    from rfe_pyro.inference.estimate import EstimateConfig
    from rfe_pyro.inference.fusion import FusionConfig

    use_threads(1)
    logs = _expand_logs(args.data)
    batch = len(logs) > 1 or any(p.is_dir() for p in args.data)
    if batch:
        for folder in (p for p in args.data if p.is_dir()):
            if args.out.is_dir() and os.path.samefile(folder, args.out):
                raise CLIError(f"--out {args.out}: is a folder of logs given to --data; give "
                               "another folder (outputs among the logs would be read as logs "
                               "by the next run on it)")
        jobs = _batch_jobs(logs, args.out, args.out_format, args.force)
    else:
        if args.out_format is not None:
            raise CLIError(f"--out-format: sets the outputs' format of several logs; for one "
                           f"log the suffix of --out says it (e.g. {args.out.with_suffix('.csv')})")
        jobs = [(logs[0], _single_target(logs[0], args.out, args.force))]
    if args.workers < 1:
        raise CLIError(f"--workers {args.workers}: must be >= 1 (processes)")
    figures = None if args.plot is None else _figure_targets(jobs, args.plot, batch, args.force)
    if args.summary is not None:
        _check_summary_target(args.summary, logs, jobs, figures, args.force)
    base, args.fuse = (_fitted_fusion(args.fusion, args.run, args.fuse)
                       if args.fusion is not None else (FusionConfig(), args.fuse or "wheel"))
    given = {k: getattr(args, k) for k in _FILTER_FLAGS if getattr(args, k) is not None}
    if given and args.fuse == "none":  # as --fusion is: a setting that would do nothing
        flags = " ".join(f"--{k}" for k in given)
        raise CLIError(f"{flags}: with --fuse none nothing is fused, so the filter's settings "
                       "do nothing; leave --fuse none out to fuse (per wheel), or the settings")
    columns = parse_column_map(args.columns)
    try:
        cfg = EstimateConfig(chunk_rows=args.chunk_rows, fuse=args.fuse,
                             alpha_unit=args.alpha_unit, columns=columns,
                             fusion=replace(base, **given), invalid_rows=args.invalid_rows,
                             time_unit=args.time_unit,
                             wheel_columns=wheel_columns_of(args))
    except ValueError as exc:
        raise CLIError(f"rfe estimate: {exc}") from None
    _estimate_jobs(args, jobs, cfg, batch, figures)


def _check_summary_target(summary: Path, logs: list[Path], jobs: list[tuple[Path, Path]],
                          figures: list[Path] | None, force: bool) -> None:
    """--summary's file: not a log it reads nor another output of the same command (the
    summary, written last, would replace the estimates), and writable like any output."""
    if summary.exists() and any(os.path.samefile(summary, log) for log in logs):
        raise CLIError(f"--summary {summary}: is an input log; give another file name")
    key = os.path.normcase(os.path.abspath(summary))
    if key in {os.path.normcase(os.path.abspath(p)) for _, p in jobs} | {
            os.path.normcase(os.path.abspath(p)) for p in figures or ()}:
        raise CLIError(f"--summary {summary}: is also where the estimates or figures go; give "
                       "another file name, e.g. summary.json")
    check_file_target(summary, "--summary", force)


def _expand_logs(paths: list[Path]) -> list[Path]:
    """The logs of --data: each file as given, each folder's .parquet and .csv files
    (compressed ones too: ``log.csv.gz``) in name order (not its subfolders')."""
    from rfe_pyro.data.campaign import folder_logs, no_logs_reason

    logs: list[Path] = []
    for p in paths:
        if p.is_dir():
            if not (found := folder_logs(p)):
                raise CLIError(f"--data {p}: holds no .parquet or .csv log"
                               f"{no_logs_reason(p)}; give a folder of logs or the files "
                               "themselves")
            logs += found
        elif p.is_file():
            logs.append(p)
        else:
            raise CLIError(f"--data {p}: no such file or folder (a .parquet or .csv log, or "
                           "a folder of them)")
    return logs


def _single_target(log: Path, out: Path, force: bool) -> Path:
    from rfe_pyro.data.csvfiles import table_output_format
    from rfe_pyro.data.validation import DataError

    try:
        table_output_format(out)
    except DataError as exc:
        raise CLIError(f"--out {exc}") from None
    if out.exists() and os.path.samefile(out, log):
        raise CLIError(f"--out {out}: is the input log; give another file name")
    check_file_target(out, "--out", force)
    return out


def _batch_jobs(logs: list[Path], out: Path, fmt: str | None,
                force: bool) -> list[tuple[Path, Path]]:
    """(log, output) of each log of a batch: ``out`` a folder, each output named after its
    log, in ``fmt`` or the log's own format; refused before any work when two logs would
    share an output, an output would replace a log, or (without ``force``) a file."""
    from rfe_pyro.data.csvfiles import TABLE_OUTPUTS
    from rfe_pyro.data.io import log_stem

    if out.name.lower().endswith(TABLE_OUTPUTS) or (out.exists() and not out.is_dir()):
        raise CLIError(f"--out {out}: several logs are written into a folder, one output "
                       f"each named after its log; give a folder, e.g. --out "
                       f"{out.with_name(log_stem(out))}-estimates")

    jobs, by_target = [], {}
    log_files = {_file_id(x) for x in logs}
    for log in logs:
        suffix = f".{fmt}" if fmt else (".parquet" if log.suffix.lower() == ".parquet"
                                        else ".csv")
        target = out / f"{log_stem(log)}{suffix}"
        key = os.path.normcase(os.path.abspath(target))
        if key in by_target:
            first = by_target[key]
            if first.exists() and os.path.samefile(first, log):
                raise CLIError(f"--data {log}: given twice; give each log once")
            raise CLIError(f"--data {first} and {log}: would both be written to {target}; "
                           "rename one, or estimate them into separate folders")
        by_target[key] = log
        if target.exists() and _file_id(target) in log_files:
            raise CLIError(f"--out {out}: would replace the log {target}; give another folder")
        check_file_target(target, "--out", force)
        jobs.append((log, target))
    return jobs


def _file_id(path: Path) -> tuple[int, int]:
    """What os.path.samefile compares: the device and inode of an existing file."""
    st = path.stat()
    return st.st_dev, st.st_ino


def _figure_targets(jobs: list[tuple[Path, Path]], plot: Path, batch: bool,
                    force: bool) -> list[Path]:
    """--plot's figure for one log, or for several a folder of figures, one per log named
    after it (PNG), each checked like an output."""
    if not batch:
        figure_format(plot, "--plot")
        check_file_target(plot, "--plot", force)
        return [plot]
    if plot.suffix or (plot.exists() and not plot.is_dir()):
        raise CLIError(f"--plot {plot}: several logs draw a figure each into a folder, named "
                       f"after its log; give a folder, e.g. --plot {plot.with_suffix('')}-"
                       "figures")
    from rfe_pyro.data.io import log_stem

    targets = [plot / f"{log_stem(log)}.png" for log, _ in jobs]
    for target in targets:
        check_file_target(target, "--plot", force)
    return targets


def _estimate_jobs(args: argparse.Namespace, jobs: list[tuple[Path, Path]], cfg,
                   batch: bool, figures: list[Path] | None) -> None:
    """Estimate each (log, output) of ``jobs`` with one load of the run, report each log's
    figures and warnings, and write each log's figure (``figures``, one per job) and
    --summary."""
    from tqdm.auto import tqdm

    from rfe_pyro.data.csvfiles import table_output_format
    from rfe_pyro.data.jsonio import json_dumps
    from rfe_pyro.data.validation import atomic_path
    from rfe_pyro.inference.estimate import estimate_logs
    from rfe_pyro.inference.workflow import (
        load_run,
        run_field_baseline,
        run_state_range,
        run_training_rows,
    )

    run = load_run(args.run)
    observe = tuple(run.config["model"]["observe"])
    states = run_state_range(run)
    baseline = run_field_baseline(run)
    trained = run_training_rows(run)  # a score on the rows it learned from is no held-out one
    drawn: dict[int, bytes] = {}  # each log's figure, written once every output is
    bars: dict[int, object] = {}  # one per log (one for all with workers), started with work
    started = time.time()
    done = [started]  # when the last chunk ended: the next log's start
    spread = args.workers > 1 and len(jobs) > 1

    def on_chunk(job: int, out) -> None:
        if job not in bars:
            for bar in bars.values():
                bar.close()
            desc = f"estimate {jobs[job][0].name}" if batch else "estimate"
            bars[job] = tqdm(unit=" rows", disable=args.quiet, desc=desc)
            bars[job].start_t = done[0]  # its rate counts the first chunk's work too
        bars[job].update(len(out))
        done[0] = time.time()

    def on_log(job: int, summary) -> None:  # with workers: a bar of logs, not of rows
        if not bars:
            bars[0] = tqdm(total=len(jobs), unit=" logs", disable=args.quiet,
                           desc=f"estimate ({args.workers} processes)")
            bars[0].start_t = started
        bars[0].update(1)

    def draw(tmps: list[Path]) -> None:  # from the finished outputs, before they are renamed
        for job, tmp in enumerate(tmps):
            first = _read_first_sequence(tmp, table_output_format(jobs[job][1]))
            if len(first):
                drawn[job] = _figure_bytes(first, jobs[job][0], figures[job])

    try:
        summaries = estimate_logs(run.model, run.guide, jobs, observe, cfg,
                                  None if spread else on_chunk, states, workers=args.workers,
                                  on_log=on_log if spread else None,
                                  before_commit=draw if figures else None,
                                  trained=trained)
    finally:
        for bar in bars.values():
            bar.close()
    results = [_report_log(log, out, summary, states, args.run, batch, baseline)
               for (log, out), summary in zip(jobs, summaries, strict=True)]
    if batch:
        rows = sum(s["rows"] for s in results)
        print(f"estimated {rows:,} rows of {len(jobs)} logs in {time.time() - started:.1f} s; "
              f"wrote {len(jobs)} outputs into {args.out}")
    if figures is not None:
        with ExitStack() as stack:  # every figure renamed into place, or none
            for job, body in drawn.items():
                stack.enter_context(atomic_path(figures[job])).write_bytes(body)
        print(f"wrote {args.plot}" if not batch else
              f"wrote {len(drawn)} figure{'' if len(drawn) == 1 else 's'} into {args.plot}")
    if args.summary is not None:
        body = results[0] if not batch else {
            "logs": results, "rows": sum(s["rows"] for s in results),
            "seconds": sum(s["seconds"] for s in results)}
        with atomic_path(args.summary) as tmp:
            tmp.write_text(json_dumps(body) + "\n")


def _read_first_sequence(path: Path, fmt: str):
    """The first sequence (run and wheel) of an estimate's output, its first _PLOT_ROWS
    rows, read in chunks."""
    import pandas as pd

    kept: list = []
    with closing(_output_chunks(path, fmt)) as chunks:  # its file closed on a break too
        for chunk in chunks:
            kept.append(_first_sequence(chunk, kept))
            if sum(map(len, kept)) >= _PLOT_ROWS:
                break  # a log's wheels may alternate row by row: read on until it is enough
    return pd.concat(kept, ignore_index=True).iloc[:_PLOT_ROWS] if kept else pd.DataFrame()


def _output_chunks(path: Path, fmt: str):
    """An estimate's output (``fmt`` one of :data:`~rfe_pyro.data.csvfiles.TABLE_OUTPUTS`,
    whatever the path's suffix: a temporary file) in chunks of 65,536 rows."""
    import pandas as pd

    from rfe_pyro.data.csvfiles import output_compression

    if fmt == ".parquet":
        import pyarrow.parquet as pq

        with closing(pq.ParquetFile(path)) as f:
            yield from (b.to_pandas() for b in f.iter_batches(65536))
    else:
        with pd.read_csv(path, chunksize=65536, compression=output_compression(fmt)) as r:
            yield from r


def _figure_bytes(first, log: Path, target: Path) -> bytes:
    """The figure of a log's first sequence (:func:`plot_mu_over_time`), in ``target``'s
    format, as bytes: drawn when every log is done, written once every output is."""
    import io

    from rfe_pyro.plots.field import plot_mu_over_time

    fig = plot_mu_over_time(first, title=f"{log.name}: first sequence")
    buf = io.BytesIO()
    fig.savefig(buf, format=target.suffix.lstrip(".").lower(), dpi=130)
    return buf.getvalue()


def _report_log(log: Path, out: Path, summary, states, run: Path, batch: bool,
                baseline: dict | None) -> dict:
    """Print one log's figures, note and warnings (each line naming the log in a batch);
    its summary as a dict, with the warnings printed by kind and level."""
    from rfe_pyro.inference.log_warnings import log_warnings

    s = summary.to_dict()
    head = f"{log.name}: " if batch else ""
    if batch:
        s = {"log": str(log), "out": str(out), **s}
    unused = s.get("rows_invalid", 0)  # written unestimated (--invalid-rows skip)
    done = f"{s['rows'] - unused:,} of {s['rows']:,} rows" if unused else f"{s['rows']:,} rows"
    print(f"{head}estimated {done} in {s['seconds']:.1f} s "
          f"({s['rows_per_second']:,.0f} rows/s)" + ("" if batch else f"; wrote {out}"))
    if summary.csv is not None and not summary.csv.is_default:
        print(f"note: read {log} as {summary.csv.describe()}", file=sys.stderr)
    warned = log_warnings(s, states, str(run), baseline)
    for w in warned:
        print(head + w.line(), file=sys.stderr)
    s["warnings"] = {w.kind: w.level for w in warned}
    if "mae" in s:
        some = (f" (its {s['rows_scored']:,} rows with one)"
                if s["rows_scored"] < s["rows"] - s.get("rows_invalid", 0) else "")
        line = f"{head}against the log's mu{some}: per sample MAE {s['mae']:.4f}, 90 % " \
               f"coverage {100 * s['coverage_90']:.1f} %"
        if "fused_mae" in s:
            line += (f"; fused MAE {s['fused_mae']:.4f}, 90 % coverage "
                     f"{100 * s['fused_coverage_90']:.1f} %")
        if seen := s.get("rows_scored_training"):
            line += f" ({seen:,} of them training rows: no held-out figure)"
        print(line)
    return s


def _first_sequence(out, kept: list):
    """The rows of the log's first sequence (run and wheel) in this chunk."""
    first = kept[0].iloc[0] if kept and len(kept[0]) else out.iloc[0]
    mask = None
    for col in ("run_id", "wheel"):
        if col in out.columns:
            m = out[col] == first[col]
            mask = m if mask is None else mask & m
    return out if mask is None else out[mask]


def add_estimate(sub) -> None:
    from rfe_pyro.data.schema import TIME_UNITS
    from rfe_pyro.inference.estimate import FUSE_BY, INVALID_ROWS
    from rfe_pyro.inference.fusion import FusionConfig

    d = FusionConfig()
    es = sub.add_parser(
        "estimate", help=COMMANDS["estimate"],
        description="Run a trained estimator over every row of a log (CSV or Parquet in the "
        "schema: kappa, alpha [rad], Fz, Fx, Fy [N], optional t [s], run_id, wheel, mu; a CSV "
        "in its own encoding, separator and decimal mark), in chunks (bounded memory), and "
        "fuse the samples over time with a Bayesian filter on a grid (random walk with change "
        "points). Writes per row mu_mean, mu_sd, mu_q05/50/95, excitation, force_z (the "
        "largest |z| of the row's forces under the run's tire model: above 3, forces it does "
        "not explain), beyond_training (the row's state lies beyond the run's training "
        "states: an extrapolation) and mu_fused_mean, mu_fused_sd, mu_fused_q05/50/95. "
        "Several logs (or folders of them) go into the folder --out, one output each.",
        formatter_class=Help)
    es.add_argument("run", type=Path, help="run folder from rfe train")
    es.add_argument("--data", type=Path, nargs="+", required=True, metavar="LOG",
                    help="the log (.parquet or .csv); several logs, or folders of them, are "
                    "each estimated into the folder --out (the run loaded once; all "
                    "outputs written or none)")
    es.add_argument("--out", type=Path, required=True,
                    help="output file (.parquet, .csv, or .csv.gz, .csv.bz2, .csv.xz "
                    "compressed); with several logs a folder, each output named after its log")
    es.add_argument("--out-format", choices=("parquet", "csv", "csv.gz", "csv.bz2", "csv.xz"),
                    help="with several logs: the outputs' format (default: each log's own, "
                    "a compressed CSV's as a plain .csv)")
    es.add_argument("--fuse", choices=tuple(FUSE_BY), default=None,
                    help="one filter per run and wheel, per run (all wheels share the road), "
                    "or no fusion (default: wheel, or the one --fusion was fitted with)")
    es.add_argument("--fusion", type=Path, metavar="FIT.json",
                    help="the filter's settings chosen by rfe fusion-fit for this run (the "
                    "flags below override single settings)")
    for name, kind, text in (
            ("drift", finite, "random-walk sd of mu per sqrt(second) between samples"),
            ("hazard", finite, "friction change points per second (jumps to a fresh prior "
                              "draw)"),
            ("temper", finite, "power on each sample's term at 100 Hz, in (0, 1]: below 1 "
                              "for correlated samples (scaled with the log's sample rate, "
                              "so the evidence per second stays)"),
            ("floor", finite, "sd of the error a stretch's samples share, added to the fused "
                             "posterior"),
            ("block", int, "samples per process step of the filter (each step spans "
                           "the time since the last, so the block trades speed against the "
                           "process's time resolution, not its rates)")):
        es.add_argument(f"--{name}", type=kind, help=f"{text} (default {getattr(d, name):.4g})")
    es.add_argument("--chunk-rows", type=int, default=65536, help="rows per chunk")
    es.add_argument("--workers", type=int, default=1, metavar="N",
                    help="with several logs: processes estimating logs side by side, one "
                    "thread each (each output the same bytes)")
    es.add_argument("--invalid-rows", choices=INVALID_ROWS, default="refuse",
                    help="rows whose values no estimate can use (NaN or inf, a load or "
                    "friction not above 0: a logger's dropouts, a lifted wheel): refuse the "
                    "log naming the first, or skip: write them with NaN estimates and valid "
                    "False, count them per fault, and fuse the other rows")
    es.add_argument("--alpha-unit", choices=("rad", "deg"), default="rad",
                    help="unit of the slip-angle column")
    es.add_argument("--time-unit", choices=tuple(TIME_UNITS), default="s",
                    help="unit of the time column t (the output's t is in seconds)")
    es.add_argument("--columns", help="the log's own names of schema columns, e.g. "
                    f"kappa=SR,alpha=SA,t=time (default: the schema's names){NEGATED_COLUMN}")
    add_wheel_flags(es, "read and written a row per wheel")
    es.add_argument("--plot", type=Path, help="figure of mu over time (first sequence); with "
                    "several logs a folder, a figure per log named after it")
    es.add_argument("--summary", type=Path, help="write the summary (rows, speed, the "
                    "checks' counts, the warnings printed by kind, scores against the log's "
                    "mu) as JSON here")
    add_force(es, "output file")
    add_quiet(es)
    es.set_defaults(func=_cmd_estimate)


#: test rows on which an export is checked against the PyroModule it came from
_CHECK_ROWS = 20_000
#: the agreement an export must reach per format (absolute, on mu's mean, sd and quantiles):
#: TorchScript runs torch's own kernels (measured: 0); onnxruntime's round otherwise, and a
#: mixture's sd, its second moment less its squared mean in float32, carries that rounding
#: (measured: up to 1.4e-5 on the default's runs, 6e-7 on a Normal guide)
EXPORT_TOLERANCE = {"torchscript": 1e-6, "onnx": 5e-5}


def _cmd_export(args: argparse.Namespace) -> None:
    import hashlib

    import numpy as np
    import torch

    from rfe_pyro._version import __version__
    from rfe_pyro.data.schema import STATE_COLUMNS
    from rfe_pyro.data.tensors import TireData
    from rfe_pyro.data.validation import AXES, atomic_path
    from rfe_pyro.evaluation.workflow import run_data
    from rfe_pyro.inference.export import (
        FLAGGED_OUTPUTS,
        OUTPUTS,
        export_onnx,
        export_torchscript,
    )
    from rfe_pyro.inference.predict import posterior_summary
    from rfe_pyro.inference.workflow import load_run, run_state_range

    use_threads(1)
    fmt = {".pt": "torchscript", ".onnx": "onnx"}.get(args.out.suffix.lower())
    if fmt is None:
        raise CLIError(f"--out {args.out}: use a .pt file (TorchScript) or .onnx (ONNX)")
    check_file_target(args.out, "--out", args.force)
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
    states = run_state_range(run)
    if args.flag_beyond and states is None:
        raise CLIError(f"--flag-beyond: {args.run} records no training states and its "
                       "training file is not found; retrain it, or export without the flag")
    flag = states if args.flag_beyond else None
    rows = run_data(run, require_mu=False).test.iloc[:_CHECK_ROWS]
    data = TireData.from_frame(rows, observe)
    meta = {"format": fmt, "rfe_pyro": __version__, "run": str(args.run.absolute()),
            "guide": run.config["guide"]["guide"], "inputs": list(STATE_COLUMNS),
            "forces": list(observe),
            "outputs": list(FLAGGED_OUTPUTS if flag is not None else OUTPUTS),
            "guide_sha256": hashlib.sha256((args.run / "guide.pt").read_bytes()).hexdigest(),
            "units": "inputs: kappa [-], alpha [rad], Fz [N]; forces [N]", "axes": AXES,
            # what a deployment cannot ask the run: where its estimates are extrapolations
            "training_states": None if states is None else states.to_dict()}
    with atomic_path(args.out) as tmp:
        try:
            if fmt == "torchscript":
                export_torchscript(run.guide, tmp, data.inputs[:256], data.obs[:256], meta,
                                   flag)
            else:
                export_onnx(run.guide, tmp, data.inputs[:256], data.obs[:256], meta, flag)
        except ValueError as exc:
            raise CLIError(f"rfe export: {exc}") from None
        got = _run_export(tmp, fmt, data)
        with torch.no_grad():  # the run's read-out as rfe estimate gives it
            want = posterior_summary(run.guide.posterior(data.inputs, data.obs))
        diff = float(abs(got[:, :len(OUTPUTS)] - want.double().numpy()).max())
        if not diff <= EXPORT_TOLERANCE[fmt]:
            raise RuntimeError(f"the exported estimator differs from the run's by {diff:.3g} "
                               f"(more than {EXPORT_TOLERANCE[fmt]:g}) on its test rows")
        flagged = ""
        if flag is not None:  # the flag is rfe estimate's on the rows as the export sees them
            x = data.inputs.double().numpy()
            beyond = np.logical_or.reduce(list(flag.beyond(x[:, 0], x[:, 1], x[:, 2]).values()))
            if not np.array_equal(got[:, -1], beyond.astype(np.float64)):
                raise RuntimeError("the exported estimator's beyond_training flag differs from "
                                   "the run's training states on its test rows")
            flagged = f"; {int(beyond.sum()):,} of them beyond the training states, flagged"
    print(f"wrote {args.out} ({fmt}; {args.out.stat().st_size / 1024:.0f} KiB): largest "
          f"difference to the run's posterior on {len(data):,} test rows {diff:.2g}{flagged}")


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


def add_export(sub) -> None:
    ex = sub.add_parser(
        "export", help=COMMANDS["export"],
        description="Export the amortized friction estimator with its normalizer and "
        "metadata: forward(inputs [kappa, alpha rad, Fz N], forces [N]) -> [mu_mean, mu_sd, "
        "mu_q05, mu_q50, mu_q95] (and beyond_training with --flag-beyond). Loading needs only "
        "torch (or onnxruntime). The export is checked against the run on its test rows "
        "before it is written.",
        formatter_class=Help)
    ex.add_argument("run", type=Path, help="run folder from rfe train")
    ex.add_argument("--out", type=Path, required=True,
                    help="file to write: .pt (TorchScript) or .onnx (ONNX, Normal guide)")
    ex.add_argument("--flag-beyond", action="store_true",
                    help="a sixth output, beyond_training: 1.0 where a row lies beyond the "
                    "run's training states (rfe estimate's flag), else 0.0")
    add_force(ex, "export")
    add_quiet(ex)
    ex.set_defaults(func=_cmd_export)


def _cmd_fusion_fit(args: argparse.Namespace) -> None:
    import pandas as pd
    from tqdm.auto import tqdm

    from rfe_pyro.data.io import parse_column_map
    from rfe_pyro.data.jsonio import json_dumps
    from rfe_pyro.data.logs import iter_log_chunks
    from rfe_pyro.data.provenance import resolve_data
    from rfe_pyro.data.validation import DataError, ValueFault, atomic_path
    from rfe_pyro.inference.estimate import (
        FUSE_BY,
        EstimateConfig,
        check_log_head,
        unmapped_columns,
    )
    from rfe_pyro.inference.fusion import FILTER_VERSION
    from rfe_pyro.inference.fusion_fit import (
        FIT_MIN_ROWS,
        FusionCandidates,
        check_fusion_fit,
        coverage_se,
        fit_for_run,
        validation_log,
    )
    from rfe_pyro.inference.log_warnings import unmapped_warning
    from rfe_pyro.inference.workflow import load_run, training_table

    use_threads(1)
    if args.out.suffix.lower() != ".json":
        raise CLIError(f"--out {args.out}: use a .json file name")
    check_file_target(args.out, "--out", args.force)
    logs = _expand_logs(args.data) if args.data is not None else None
    if args.data is None and (args.columns or args.alpha_unit != "rad"
                              or args.invalid_rows != "refuse"
                              or args.wheel_columns or args.wheels):
        raise CLIError("--columns, --alpha-unit, --invalid-rows and --wheel-columns "
                       "describe --data's log; the "
                       "run's own validation runs are read as it was trained: drop them or "
                       "pass --data")
    wheel_columns = wheel_columns_of(args)
    identity = _run_identity(args.run)
    try:
        candidates = FusionCandidates(**{k: tuple(v) for k in ("temper", "drift", "hazard",
                                                               "floor")
                                         if (v := getattr(args, k)) is not None})
    except ValueError as exc:
        raise CLIError(f"rfe fusion-fit: {exc}") from None
    run = load_run(args.run)
    observe = tuple(run.config["model"]["observe"])
    require = ("kappa", "alpha", "Fz", "mu", *observe)
    if args.data is None:
        train = resolve_data(run.config["data"], args.run, "train")
        if train is None:
            raise CLIError(f"{args.run}: the run's training file is not found; pass --data "
                           "with a log (with mu) that the run was not trained on")
        # the run's names and units, and --time-unit (rfe train does not read t)
        df = training_table(train, run.config["data"], (*require, "run_id"), args.time_unit)
        try:
            df = validation_log(df, run.config["train"])
        except ValueError as exc:
            raise CLIError(f"rfe fusion-fit {args.run}: {exc} (--data)") from None
        source = f"the run's validation runs of {train}"
    else:
        read = EstimateConfig(alpha_unit=args.alpha_unit, columns=parse_column_map(args.columns),
                              invalid_rows=args.invalid_rows, time_unit=args.time_unit,
                              wheel_columns=wheel_columns, fuse=args.fuse)  # how logs are read
        for log in logs if len(logs) > 1 else ():  # a mistake in the last found at once
            check_log_head(log, require, read)
        chunks, parts = [], []
        for log in logs:
            try:
                mine = list(iter_log_chunks(log, 1 << 20, require, read.alpha_unit,
                                            read.columns,
                                            skip_invalid=read.invalid_rows == "skip",
                                            time_unit=read.time_unit,
                                            wheel_columns=read.wheel_columns,
                                            named=FUSE_BY[args.fuse], mu_gaps=True))
            except ValueFault as exc:
                raise DataError(f"{exc}; to fit on the other rows, pass --invalid-rows skip"
                                ) from None
            chunks += mine
            if mine and (unmapped := unmapped_columns(mine[0].raw.columns, args.fuse)):
                print(f"{unmapped_warning(unmapped).line()} ({log})", file=sys.stderr)
            part = pd.concat([c.rows for c in mine], ignore_index=True)
            parts.append(part if len(logs) == 1 else _runs_of_log(part, log))
        df = pd.concat(parts, ignore_index=True)
        source = str(logs[0]) if len(logs) == 1 else f"{len(logs)} logs ({_names(logs)})"
        if skipped := sum(int((~c.valid).sum()) for c in chunks):
            print(f"note: {skipped:,} rows of {source} had values no estimate can use and "
                  "were left out of the fit (--invalid-rows skip)", file=sys.stderr)
    gaps = len(df) if "mu" not in df.columns else int(df["mu"].isna().sum())
    if gaps == len(df):
        fix = ("give --data a log with mu that the run was not trained on"
               if args.data is None else "give logs with mu")
        raise DataError(f"{source}: no row has mu; fitting the fusion scores the fused "
                        f"estimate against the true mu ({fix})")
    if gaps:
        print(f"note: {gaps:,} of {len(df):,} rows of {source} have no mu: filtered (their "
              "evidence carried on), not scored", file=sys.stderr)
    if len(df) > args.max_rows:
        raise CLIError(f"{source}: {len(df):,} rows, more than --max-rows {args.max_rows:,} "
                       "(the fit holds every row's terms in memory, 2 kB a row); give a "
                       "shorter log or raise --max-rows")
    if args.margin < 0:  # a finite number by its type
        raise CLIError(f"--margin {args.margin}: must be >= 0 (standard errors)")
    n_filters = len(candidates) // len(candidates.floor)
    with tqdm(total=n_filters, unit=" settings", disable=args.quiet, desc="fusion fit") as bar:
        fit = fit_for_run(run.model, run.guide, df, observe, args.fuse, candidates,
                          rule=args.rule, margin=args.margin, on_config=lambda: bar.update(1),
                          sort=logs is None)  # a training table's rows need no order
    best = fit.best_score()
    out = {"run": str(args.run.resolve()), "run_files": identity, "data": source,
           **({"logs": [str(p) for p in logs]} if logs is not None and len(logs) > 1 else {}),
           "fuse": args.fuse, "filter": FILTER_VERSION, **fit.to_dict()}
    with atomic_path(args.out) as tmp:
        tmp.write_text(json_dumps(out) + "\n")
    b = fit.best
    print(f"scored {len(candidates)} settings on {fit.rows:,} rows in {fit.sequences} "
          f"sequences ({source})")
    print(f"per sample: MAE {fit.per_sample['mae']:.4f}, 90 % coverage "
          f"{100 * fit.per_sample['coverage_90']:.1f} %")
    print(f"chosen: temper {b.temper:g}, drift {b.drift:g}, hazard {b.hazard:g}, floor "
          f"{b.floor:g}: log score {best.log_score:.3f}, coverage 50 / 90 "
          f"{100 * best.coverage_50:.1f} / {100 * best.coverage_90:.1f} % (standard error "
          f"{100 * coverage_se(0.9, fit.sequences):.1f} points at 90 % over "
          f"{fit.sequences} sequences), MAE {best.mae:.4f}")
    if fit.rows < FIT_MIN_ROWS:
        print(f"warning: a fit on {fit.rows:,} rows ({fit.sequences} sequences) is noise: the "
              "filter's settings are rates per second that a few seconds of samples cannot "
              f"tell apart; fit on {FIT_MIN_ROWS:,} rows or more (runs of several maneuvers "
              "and roads)", file=sys.stderr)
    if args.rule == "covering" and not fit.covered:
        print("note: no setting's fused 50 % and 90 % intervals covered at least nominal on "
              "these rows, so the best log score was chosen; widen the candidates (--floor, "
              "--temper)", file=sys.stderr)
    elif not check_fusion_fit(best, tolerance=0.05):
        print("note: the chosen setting's fused coverage is more than 5 points from nominal "
              "on these rows", file=sys.stderr)
    print(f"wrote {args.out}; use it with rfe estimate {args.run} --fusion {args.out}")


def _runs_of_log(df, log: Path):
    """A log's rows with run ids of their own among several logs' (``<log stem>/<run_id>``,
    or the stem where the log has none), so that no two logs' runs become one sequence."""
    from rfe_pyro.data.io import log_stem

    df, stem = df.copy(), log_stem(log)
    df["run_id"] = stem if "run_id" not in df.columns else stem + "/" + df["run_id"].astype(str)
    return df


def _names(logs: list[Path], shown: int = 3) -> str:
    names = ", ".join(p.name for p in logs[:shown])
    return names + (f", ... {logs[-1].name}" if len(logs) > shown else "")


def add_fusion_fit(sub) -> None:
    from rfe_pyro.data.schema import TIME_UNITS
    from rfe_pyro.inference.estimate import FUSE_BY, INVALID_ROWS
    from rfe_pyro.inference.fusion_fit import RULES, FusionCandidates

    c = FusionCandidates()
    ff = sub.add_parser(
        "fusion-fit", help=COMMANDS["fusion-fit"],
        description="Score every combination of the filter's temper, drift, hazard and "
        "floor by the fused posterior's log density at the true mu (a proper score: it "
        "rewards calibrated intervals) on a log with mu that the run was not trained on, by "
        "default the run's own validation runs, and write the best setting with every "
        "setting's score (log score, coverage 50 / 90 %, MAE) as JSON for rfe estimate "
        "--fusion. Never fit it on the test runs you report.",
        formatter_class=Help)
    ff.add_argument("run", type=Path, help="run folder from rfe train")
    ff.add_argument("--out", type=Path, required=True, help="the fit (.json)")
    ff.add_argument("--data", type=Path, nargs="+", metavar="LOG",
                    help="a log with mu, or several logs or folders of them (each log's runs "
                    "its own sequences) (default: the run's validation "
                    "runs, held out of its training)")
    ff.add_argument("--columns", help="--data's own names of schema columns, e.g. "
                    f"kappa=SR,alpha=SA (default: the schema's names){NEGATED_COLUMN}")
    ff.add_argument("--alpha-unit", choices=("rad", "deg"), default="rad",
                    help="unit of --data's slip-angle column")
    ff.add_argument("--time-unit", choices=tuple(TIME_UNITS), default="s",
                    help="unit of the time column t of --data, or of the run's training "
                    "file (rfe train does not read t)")
    ff.add_argument("--invalid-rows", choices=INVALID_ROWS, default="refuse",
                    help="--data's rows whose values no estimate can use (NaN or inf, a load "
                    "or friction not above 0): refuse the log naming the first, or skip: "
                    "leave them out of the fit (the filter drifts across the gap by t)")
    add_wheel_flags(ff, "read a row per wheel")
    ff.add_argument("--fuse", choices=tuple(k for k, v in FUSE_BY.items() if v is not None),
                    default="wheel", help="filter per run and wheel, or per run")
    for name in ("temper", "drift", "hazard", "floor"):
        ff.add_argument(f"--{name}", type=finite, nargs="+",
                        help="candidate values (default "
                        f"{' '.join(f'{v:.4g}' for v in getattr(c, name))})")
    ff.add_argument("--rule", choices=RULES, default="covering",
                    help="covering: the best log score among settings whose 50 %% and 90 %% "
                    "intervals cover at least nominal (they carry better to other roads); "
                    "log_score: the best log score")
    ff.add_argument("--margin", type=finite, default=0.0,
                    help="covering rule: ask each level c for coverage c + MARGIN binomial "
                    "standard errors over the fitting sequences (1 guards against picking the "
                    "sharpest setting that covers a few roads by chance)")
    ff.add_argument("--max-rows", type=int, default=2_000_000,
                    help="refuse a longer log (every row's terms are held in memory)")
    add_force(ff, "output file")
    add_quiet(ff)
    ff.set_defaults(func=_cmd_fusion_fit)
