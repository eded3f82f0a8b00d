"""The ``rfe`` command line. The only module of rfe_pyro that may import concrete models
and guides; each subcommand turns its arguments into a config and calls library code."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

__all__ = ["main", "build_parser"]


class CLIError(Exception):
    """An error to print as one line, without a traceback."""


def _cmd_tire(args: argparse.Namespace) -> None:
    import pandas as pd

    from ..tir import read_tir
    from ..tire_table import evaluate_table
    from ..validation import atomic_path

    tire = read_tir(args.tir)
    if args.inputs is None and args.plot is None:
        raise CLIError("rfe tire: give --inputs IN.csv --out OUT.csv, or --plot OUT.png")
    if args.inputs is not None:
        if args.out is None:
            raise CLIError("rfe tire: --inputs needs --out OUT.csv")
        try:
            df = pd.read_csv(args.inputs)
        except (OSError, pd.errors.ParserError, pd.errors.EmptyDataError) as exc:
            raise CLIError(f"{args.inputs}: cannot read CSV: {exc}") from None
        res = evaluate_table(tire, df, source=str(args.inputs))
        with atomic_path(args.out) as tmp:
            res.to_csv(tmp, index=False, float_format="%.17g")
        print(f"wrote {len(res)} rows to {args.out}")
    if args.plot is not None:
        from ..plots import plot_tire_curves

        fig = plot_tire_curves(tire)
        with atomic_path(args.plot) as tmp:
            fig.savefig(tmp, dpi=110, format=Path(args.plot).suffix.lstrip(".") or "png")
        print(f"wrote {args.plot}")


def _save(fig, path: Path) -> None:
    from ..validation import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format=path.suffix.lstrip(".") or "png")


def _cmd_simulate(args: argparse.Namespace) -> None:
    import time

    from ..dataset import SimConfig, simulate_dataset, summary_table, write_dataset
    from ..plots import plot_coverage, plot_maneuver_overview

    try:
        cfg = SimConfig(seed=args.seed, scale=args.scale, mu_mode=args.mu, rate=args.rate,
                        tire_front=str(args.tire) if args.tire else None,
                        tire_rear=str(args.tire_rear) if args.tire_rear else None)
    except ValueError as exc:
        raise CLIError(f"rfe simulate: {exc}") from None
    t0 = time.perf_counter()
    train, test, meta = simulate_dataset(cfg, progress=not args.quiet)
    write_dataset(args.out, train, test, meta)
    elapsed = time.perf_counter() - t0
    if not args.no_figures:
        import pandas as pd

        _save(plot_coverage(train, test), args.out / "coverage.png")
        _save(plot_maneuver_overview(pd.concat([train, test])), args.out / "maneuvers.png")
    table = summary_table(train, test)
    table["low_excitation"] = (100 * table["low_excitation"]).map("{:.1f} %".format)
    print(table.to_string(index=False))
    ends = _counts([r["end"] for r in meta["runs"]])
    print(f"runs ended: {ends}")
    print(f"wrote {args.out}/train.parquet ({len(train):,} rows), test.parquet "
          f"({len(test):,} rows), meta.json in {elapsed:.1f} s")


def _data_file(path: Path, split: str = "train") -> Path:
    if path.is_dir():
        for suffix in (".parquet", ".csv"):
            if (path / f"{split}{suffix}").exists():
                return path / f"{split}{suffix}"
        raise CLIError(f"{path}: no {split}.parquet or {split}.csv in this directory")
    return path


def _cmd_train(args: argparse.Namespace) -> None:
    from guides import GuideSpec
    from models import ModelSpec

    from ..data_io import load_table, parse_column_map
    from ..tir import read_tir
    from ..train import TrainConfig
    from .compose import train_run

    src = _data_file(args.data)
    columns = parse_column_map(args.columns)
    observe = tuple(s.strip() for s in args.observe.split(","))
    try:
        mspec = ModelSpec(prior=args.prior, likelihood=args.likelihood, decoder=args.decoder,
                          observe=observe, hidden=tuple(args.hidden))
        gspec = GuideSpec(guide=args.guide, hidden=tuple(args.hidden),
                          label_update=not args.paper_guide)
        tcfg = TrainConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr,
                           elbo=args.elbo, labelled_fraction=args.labelled_fraction,
                           seed=args.seed, progress=not args.quiet,
                           supervised_weight=args.supervised_weight)
    except ValueError as exc:
        raise CLIError(f"rfe train: {exc}") from None
    require = ("kappa", "alpha", "Fz", *observe, "mu")
    df = load_table(src, columns=columns, require=require, alpha_unit=args.alpha_unit)
    tire = read_tir(args.tire) if mspec.decoder != "mlp" else None
    try:
        run = train_run(df, args.out, mspec, gspec, tcfg, tire=tire,
                        baseline=not args.no_baseline,
                        data_info={"path": str(src), "columns": columns,
                                   "alpha_unit": args.alpha_unit})
    except ValueError as exc:
        raise CLIError(f"rfe train: {exc}") from None
    h = run.history
    print(f"trained {mspec.decoder} decoder, {mspec.prior} prior, {mspec.likelihood} "
          f"likelihood, {gspec.guide} guide on {len(df):,} rows: {h['steps'][-1]} steps in "
          f"{h['seconds']:.0f} s, best validation -ELBO {min(h['val_loss'] or [float('nan')]):.3f}"
          f" nats/row at step {h['best_step']}{' (early stop)' if h['stopped_early'] else ''}")
    print(f"wrote {args.out}")


def _cmd_evaluate(args: argparse.Namespace) -> None:
    import json

    from ..data_io import load_table, parse_column_map
    from ..evaluate import EvalConfig
    from ..report import methods_table, table_ii
    from .compose import evaluate_run, load_trained

    run = load_trained(args.run)
    observe = tuple(run.config["model"]["observe"])
    require = ("kappa", "alpha", "Fz", *observe, "mu")
    columns = parse_column_map(args.columns)
    if args.data is None:
        src = run.config["data"].get("path")
        if not src:
            raise CLIError("rfe evaluate: the run does not record its data; give --data")
        data_dir = Path(src).parent
    else:
        data_dir = args.data if args.data.is_dir() else None
    meta = None
    if data_dir is not None:
        test = load_table(_data_file(data_dir, "test"), columns, require, args.alpha_unit)
        train_f = data_dir / "train.parquet"
        train = load_table(train_f, columns, require, args.alpha_unit) if train_f.exists() else None
        if (data_dir / "meta.json").exists():
            meta = json.loads((data_dir / "meta.json").read_text())
    else:
        test = load_table(args.data, columns, require, args.alpha_unit)
        train = None
    cfg = EvalConfig(max_rows=args.max_rows, oracle=not args.no_oracle, progress=not args.quiet)
    ev, out = evaluate_run(args.run, test, train, meta, cfg)
    print(table_ii(ev.metrics))
    print()
    print(methods_table(ev.metrics))
    if meta is not None and "oracle" not in ev.metrics and not args.no_oracle:
        print("(no oracle: the simulator's tire could not be matched by SHA-256)")
    print(f"wrote {out}/report.md, metrics.json and figures")


def _cmd_demo(args: argparse.Namespace) -> None:
    import json
    import time

    t0 = time.perf_counter()
    data, run = args.out / "data", args.out / "run"
    steps = args.steps or (4000 if args.scale == "small" else 20000)
    print(f"[1/3] simulating the {args.scale} dataset into {data}")
    if main(["simulate", "--out", str(data), "--scale", args.scale, "--seed", str(args.seed),
             "--mu", args.mu, *(["--quiet"] if args.quiet else [])]) != 0:
        raise CLIError("rfe demo: simulation failed")
    print(f"[2/3] training the default model (at most {steps} SVI steps) into {run}")
    if main(["train", str(data), "--out", str(run), "--steps", str(steps), "--seed",
             str(args.seed), *(["--quiet"] if args.quiet else [])]) != 0:
        raise CLIError("rfe demo: training failed")
    print("[3/3] evaluating against the oracle, discrete Bayes and the L2 baseline")
    if main(["evaluate", str(run), "--data", str(data), "--max-rows", str(args.max_rows),
             *(["--quiet"] if args.quiet else [])]) != 0:
        raise CLIError("rfe demo: evaluation failed")
    metrics = json.loads((run / "eval" / "metrics.json").read_text())
    if args.results is not None:
        from ..report import render_results

        args.results.parent.mkdir(parents=True, exist_ok=True)
        cmd = " ".join(["rfe demo", "--scale", args.scale, "--mu", args.mu, "--seed",
                        str(args.seed), "--out", str(args.out), "--results", str(args.results)])
        import shutil

        img = args.results.parent / "img" / "results"
        img.mkdir(parents=True, exist_ok=True)
        figs = sorted((run / "eval").glob("*.png"))
        for f in figs:
            shutil.copy(f, img / f.name)
        links = [f"img/results/{f.name}" for f in figs]
        args.results.write_text(render_results(metrics, cmd, run / "eval", links))
        print(f"wrote {args.results}")
    print(f"demo done in {time.perf_counter() - t0:.0f} s; report: {run / 'eval' / 'report.md'}")


def _cmd_reference(args: argparse.Namespace) -> None:
    from ..data_io import load_table
    from ..vi_check import ReferenceConfig
    from .compose import load_trained, reference_run

    run = load_trained(args.run)
    if args.data is None:
        src = run.config["data"].get("path")
        if not src:
            raise CLIError("rfe reference: the run does not record its data; give --data")
        path = _data_file(Path(src).parent, "test")
    else:
        path = _data_file(args.data, "test")
    observe = tuple(run.config["model"]["observe"])
    df = load_table(path, require=("kappa", "alpha", "Fz", *observe))
    try:
        cfg = ReferenceConfig(points=args.points, chains=args.chains, warmup=args.warmup,
                              draws=args.draws, seed=args.seed, progress=not args.quiet)
    except ValueError as exc:
        raise CLIError(f"rfe reference: {exc}") from None
    m, out = reference_run(args.run, df, cfg)
    print((out / "report.md").read_text().split("## ArviZ")[0])
    print(f"wrote {out}")


def _counts(items: list[str]) -> str:
    from collections import Counter

    return ", ".join(f"{k} {v}" for k, v in sorted(Counter(items).items()))


def build_parser() -> argparse.ArgumentParser:
    from ..tir import default_tire_path

    p = argparse.ArgumentParser(prog="rfe", description="Road friction estimation on Pyro.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    t = sub.add_parser("tire", help="evaluate a Magic Formula .tir file on a table, or plot it",
                       description="Evaluate MF 6.1 (MFeval useMode 111) on a CSV of tire "
                       "states, or draw its classic curves.")
    t.add_argument("tir", nargs="?", type=Path, default=default_tire_path(),
                   help="tire property file (default: the shipped MF 6.1 sample tire)")
    t.add_argument("--inputs", type=Path, help="CSV with Fz_N,kappa,alpha_rad,gamma_rad,Vx_mps"
                   " and optional LMUX,LMUY (default 1)")
    t.add_argument("--out", type=Path, help="output CSV: the inputs plus Fx_N,Fy_N,Mz_Nm,mux,muy")
    t.add_argument("--plot", type=Path, help="write the tire-curve figure (PNG) here")
    t.set_defaults(func=_cmd_tire)

    s = sub.add_parser("simulate", help="simulate the maneuver dataset (paper Table I)",
                       description="Simulate the paper's handling maneuvers on roads of known "
                       "friction with a two-track vehicle and Magic Formula tires; write "
                       "train.parquet, test.parquet, meta.json and two figures.")
    s.add_argument("--out", type=Path, required=True, help="output directory")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--tire", type=Path, help="front (and rear) .tir file; default shipped tire")
    s.add_argument("--tire-rear", type=Path, help="rear .tir file if different")
    s.add_argument("--scale", choices=("small", "paper"), default="paper",
                   help="paper: 129 runs split as in the paper; small: 17 runs for tests/demo")
    s.add_argument("--mu", choices=("discrete", "continuous"), default="discrete",
                   help="road friction: the 10 levels 0.1..1.0, or uniform on [0.1, 1.0]")
    s.add_argument("--rate", type=float, default=100.0, help="sample rate, Hz")
    s.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=_cmd_simulate)

    from guides import GUIDES
    from models.decoders import DECODERS
    from models.likelihoods import LIKELIHOODS
    from models.priors import PRIORS

    tr = sub.add_parser(
        "train", help="train the tire model and friction estimator by SVI",
        description="Learn p(F | mu, kappa, alpha, Fz) and q(mu | F, kappa, alpha, Fz) jointly "
        "by SVI, and the L2 baseline; write a run directory.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    tr.add_argument("data", type=Path, help="directory with train.parquet (rfe simulate), or a "
                    "Parquet/CSV file in the data schema")
    tr.add_argument("--out", type=Path, required=True, help="run directory to write")
    tr.add_argument("--prior", choices=sorted(PRIORS), default="normal",
                    help="prior on mu: normal (paper), truncnormal on (0, 1.5), beta on (0, 1.2)")
    tr.add_argument("--likelihood", choices=sorted(LIKELIHOODS), default="gaussian",
                    help="force likelihood: gaussian (paper) or studentt (robust)")
    tr.add_argument("--decoder", choices=DECODERS, default="mlp",
                    help="mlp (paper), mf (Magic Formula, learnable), hybrid (MF + MLP)")
    tr.add_argument("--guide", choices=GUIDES, default="amortized",
                    help="amortized Normal (paper), bounded (TruncatedNormal; needs a bounded "
                    "prior), per-row (non-amortized)")
    tr.add_argument("--tire", type=Path, default=default_tire_path(),
                    help="initial .tir for the mf and hybrid decoders")
    tr.add_argument("--labelled-fraction", type=float, default=0.5,
                    help="share of training rows with the informative prior N(mu_GT, sigma^2)")
    tr.add_argument("--observe", default="Fx,Fy", help="observed forces: Fx,Fy or Fx,Fy,Mz")
    tr.add_argument("--hidden", type=int, nargs="+", default=[20, 100], help="hidden sizes")
    tr.add_argument("--elbo", choices=("meanfield", "trace"), default="meanfield",
                    help="TraceMeanField_ELBO (analytic KL, paper) or Trace_ELBO")
    tr.add_argument("--steps", type=int, default=20000, help="maximum SVI steps")
    tr.add_argument("--batch-size", type=int, default=1024)
    tr.add_argument("--lr", type=float, default=1e-3)
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--columns", help="column mapping for other names, e.g. kappa=SR,alpha=SA")
    tr.add_argument("--alpha-unit", choices=("rad", "deg"), default="rad")
    tr.add_argument("--supervised-weight", type=float, default=1.0,
                    help="weight of the labelled term -log q(mu_GT | F) (Kingma et al. 2014)")
    tr.add_argument("--paper-guide", action="store_true",
                    help="labelled rows use the plain amortized q (the paper) instead of q "
                    "updated in closed form by their informative prior")
    tr.add_argument("--no-baseline", action="store_true", help="skip the L2 baseline")
    tr.add_argument("--quiet", action="store_true", help="no progress bar")
    tr.set_defaults(func=_cmd_train)

    ev = sub.add_parser("evaluate", help="score a trained run (Table II, references, figures)",
                        description="Evaluate a run on test (and train) data: the paper's "
                        "measures, the L2 baseline and, for simulated data, the exact oracle "
                        "posteriors and discrete Bayes; writes RUN_DIR/eval/.",
                        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ev.add_argument("run", type=Path, help="run directory from rfe train")
    ev.add_argument("--data", type=Path, help="data directory (test.parquet, train.parquet, "
                    "meta.json) or one file to score as test; default: the run's training data "
                    "directory")
    ev.add_argument("--max-rows", type=int, default=30000, help="rows scored per split")
    ev.add_argument("--no-oracle", action="store_true", help="skip the reference posteriors")
    ev.add_argument("--columns", help="column mapping, e.g. kappa=SR,alpha=SA")
    ev.add_argument("--alpha-unit", choices=("rad", "deg"), default="rad")
    ev.add_argument("--quiet", action="store_true")
    ev.set_defaults(func=_cmd_evaluate)

    rf = sub.add_parser("reference", help="NUTS and exact posteriors vs the amortized VI",
                        description="Reference posteriors on a subset of rows under the trained "
                        "model (NUTS, quadrature), compared with VI: agreement, gaps, PSIS, SBC; "
                        "writes RUN_DIR/reference/.",
                        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    rf.add_argument("run", type=Path)
    rf.add_argument("--data", type=Path, help="data directory or file (default: the run's "
                    "test.parquet)")
    rf.add_argument("--points", type=int, default=200)
    rf.add_argument("--chains", type=int, default=2)
    rf.add_argument("--warmup", type=int, default=300)
    rf.add_argument("--draws", type=int, default=500)
    rf.add_argument("--seed", type=int, default=0)
    rf.add_argument("--quiet", action="store_true")
    rf.set_defaults(func=_cmd_reference)

    de = sub.add_parser("demo", help="simulate, train and evaluate in one go",
                        description="The main job on the built-in default: simulate a dataset, "
                        "train the default model, evaluate it and print the Table II layout.",
                        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    de.add_argument("--out", type=Path, default=Path("runs/demo"))
    de.add_argument("--scale", choices=("small", "paper"), default="small")
    de.add_argument("--mu", choices=("discrete", "continuous"), default="discrete")
    de.add_argument("--seed", type=int, default=0)
    de.add_argument("--steps", type=int, help="maximum SVI steps (default 4000 small, "
                    "20000 paper)")
    de.add_argument("--max-rows", type=int, default=20000, help="rows scored per split")
    de.add_argument("--results", type=Path, help="also write a results page (docs/results.md)")
    de.add_argument("--quiet", action="store_true")
    de.set_defaults(func=_cmd_demo)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    from ..runs import CheckpointError
    from ..tir import TirError
    from ..validation import DataError

    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except (CLIError, TirError, DataError, CheckpointError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
