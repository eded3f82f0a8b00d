"""Single-row latency and batched throughput of the friction estimator: the PyroModule
(guide.posterior and its read-outs), the TorchScript export and the ONNX export (when
onnxruntime is installed), side by side in one run, one thread each.

Run: .venv/bin/python benchmarks/bench_export.py [RUN] [--threads N] [--flag-beyond]
     (default: runs/demo/run, 1 thread; --flag-beyond: the export with the training states'
     flag, rfe export --flag-beyond's)
Single row: median of 20 repeats of 500 calls; batched: rows/s over the run's test rows
(up to 200,000, tiled).
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from rfe_pyro import load_run
from rfe_pyro.data.tensors import TireData
from rfe_pyro.evaluation.workflow import run_data
from rfe_pyro.inference.export import (
    export_onnx,
    export_torchscript,
    load_exported,
    summary_module,
)
from rfe_pyro.inference.workflow import run_state_range


def _latency(fn, repeats: int = 20, calls: int = 500) -> float:
    for _ in range(200):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        times.append((time.perf_counter() - t0) / calls)
    return statistics.median(times) * 1e6


def _ort_session(ort, path: str, threads: int):
    so = ort.SessionOptions()
    so.intra_op_num_threads, so.inter_op_num_threads = threads, 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])


def _throughput(fn, rows: int) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(3):
        fn()
    return 3 * rows / (time.perf_counter() - t0)


def main() -> None:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", nargs="?", type=Path, default=Path("runs/demo/run"))
    ap.add_argument("--threads", type=int, default=1, help="intra-op threads of torch and ORT")
    ap.add_argument("--flag-beyond", action="store_true",
                    help="with the training states' flag (a sixth output)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    run_dir = args.run
    run = load_run(run_dir)
    observe = tuple(run.config["model"]["observe"])
    df = run_data(run, require_mu=False).test
    reps = -(-200_000 // len(df))
    data = TireData.from_frame(df, observe)
    x, f = data.inputs.repeat(reps, 1)[:200_000], data.obs.repeat(reps, 1)[:200_000]
    x1, f1 = x[:1].clone(), f[:1].clone()
    states = run_state_range(run) if args.flag_beyond else None
    if args.flag_beyond and states is None:
        raise SystemExit(f"{run_dir}: the run records no training states")
    eager = summary_module(run.guide, states)
    rows = []
    with torch.no_grad(), tempfile.TemporaryDirectory() as tmp:
        rows.append(("PyroModule (eager)", _latency(lambda: eager(x1, f1)),
                     _throughput(lambda: eager(x, f), len(x))))
        export_torchscript(run.guide, Path(tmp) / "e.pt", x[:256], f[:256], {}, states)
        ts, _ = load_exported(Path(tmp) / "e.pt")
        ts = torch.jit.optimize_for_inference(torch.jit.freeze(ts)) if hasattr(
            ts, "graph") else ts
        rows.append(("TorchScript (frozen)", _latency(lambda: ts(x1, f1)),
                     _throughput(lambda: ts(x, f), len(x))))
        try:
            import onnxruntime as ort
        except ImportError:
            ort = None
        if ort is not None:
            try:
                export_onnx(run.guide, Path(tmp) / "e.onnx", x[:256], f[:256], {}, states)
            except ValueError as exc:
                print(f"(no ONNX: {exc})")
            else:
                onnx = str(Path(tmp) / "e.onnx")
                sess = _ort_session(ort, onnx, args.threads)
                # one row: a single-thread session (a thread pool only adds hand-over time)
                # with the input and output buffers bound once, as a real-time loop runs it
                single = _ort_session(ort, onnx, 1)
                a1, b1 = x1.numpy(), f1.numpy()
                a, b = x.numpy(), f.numpy()
                rows.append(("ONNX Runtime", _latency(
                    lambda: single.run(None, {"inputs": a1, "forces": b1})),
                    _throughput(lambda: sess.run(None, {"inputs": a, "forces": b}), len(a))))
                io = single.io_binding()
                io.bind_cpu_input("inputs", a1)
                io.bind_cpu_input("forces", b1)
                for o in single.get_outputs():
                    io.bind_output(o.name)
                rows.append(("ONNX Runtime, IO bound", _latency(
                    lambda: single.run_with_iobinding(io)), float("nan")))
        ref = eager(x[:20000], f[:20000]).numpy()
        diff = np.abs(ts(x[:20000], f[:20000]).numpy() - ref).max()
    print(f"run {run_dir} ({run.config['guide']['guide']} guide), {args.threads} thread(s)"
          f"{', with the beyond_training flag' if states is not None else ''}")
    print("| estimator | single row [us] | batched [M rows/s] |")
    print("|---|---|---|")
    for name, lat, thr in rows:
        print(f"| {name} | {lat:.1f} | {'-' if thr != thr else f'{thr / 1e6:.2f}'} |")
    print(f"frozen TorchScript vs eager, max |difference| on 20,000 rows: {diff:.2g}")


if __name__ == "__main__":
    main()
