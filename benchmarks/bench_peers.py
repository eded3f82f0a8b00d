"""The peer a statistician would pick instead: sbi's NPE, trained on the same training rows
as a run and scored on the same test rows, beside the run and the oracle.

Run: .venv/bin/python benchmarks/bench_peers.py RUN [RUN ...] [--estimators mdn nsf]
Needs the optional extra (``pip install -c constraints.txt -e '.[peers]'``) and each RUN
evaluated first (``rfe evaluate RUN``): its eval/metrics.json gives our and the oracle's
figures, and the test rows are the same seeded subset ``rfe evaluate`` scores.

NPE sees the run's own encoder features (asinh-scaled slips, standardized load, F / Fz),
so the comparison is of the inference, not of the preprocessing. Prints a Markdown table:
MSLL (mean -log density at the truth), CRPS, MAE of the posterior mean, coverage of central
68/95/99 % intervals, training seconds and microseconds per row (one batched pass).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from _page import add_page_arguments, check_page  # the helper beside this script

from rfe_pyro import load_run
from rfe_pyro.data.tensors import TireData
from rfe_pyro.data.validation import write_section
from rfe_pyro.evaluation.evaluate import TAUS, EvalConfig, mu_metrics, subset_rows
from rfe_pyro.evaluation.workflow import run_data

DRAWS = 400  # posterior draws per test row for NPE's quantiles and interval coverage


def _features(run, df) -> torch.Tensor:
    d = TireData.from_frame(df, tuple(run.config["model"]["observe"]))
    with torch.no_grad():
        return run.model.normalizer.encoder_features(d.inputs, d.obs).float()


def npe(run, train, test, estimator: str, seed: int, max_epochs: int) -> dict:
    from sbi.inference import NPE
    from sbi.utils import BoxUniform

    torch.manual_seed(seed)
    x, theta = _features(run, train), torch.as_tensor(train["mu"].to_numpy(), dtype=torch.float32)
    lo, hi = float(theta.min()), float(theta.max())
    prior = BoxUniform(torch.tensor([lo - 0.05]), torch.tensor([hi + 0.05]))
    inf = NPE(prior=prior, density_estimator=estimator, show_progress_bars=False)
    inf.append_simulations(theta[:, None], x)
    t0 = time.perf_counter()
    de = inf.train(training_batch_size=1024, max_num_epochs=max_epochs, stop_after_epochs=10)
    seconds = time.perf_counter() - t0
    xt = _features(run, test)
    y = test["mu"].to_numpy(np.float64)
    with torch.no_grad():
        t0 = time.perf_counter()
        lp = de.log_prob(torch.as_tensor(y, dtype=torch.float32)[None, :, None], condition=xt)
        us = (time.perf_counter() - t0) / len(y) * 1e6
        s = torch.cat([de.sample((DRAWS,), condition=xt[i:i + 4096])[..., 0]
                       for i in range(0, len(xt), 4096)], 1).double().numpy()
    pit = ((s <= y).sum(0) + 0.5) / (DRAWS + 1)  # a rank in (0, 1), never on its ends
    quant = np.quantile(s, TAUS, axis=0).T
    m = mu_metrics(y, s.mean(0), -lp[0].double().numpy(), pit, quant,
                   train["mu"].to_numpy())
    return {**m, "train_s": seconds, "us_per_row": us,
            "epochs": int(inf.summary["epochs_trained"][-1])}


def _cached(cache: Path, run_dir: Path, est: str, epochs: int, fit) -> dict:
    """NPE's figures for (run, estimator, epochs), trained once: a finished fit is read back
    from ``cache`` (keyed by the run's manifest hash), so a page can be rewritten at once."""
    import hashlib

    key = hashlib.sha256((run_dir / "manifest.json").read_bytes()).hexdigest()[:16]
    f = cache / f"{run_dir.name}-{key}-{est}-e{epochs}.json"
    if f.is_file():
        return json.loads(f.read_text())
    m = fit()
    cache.mkdir(parents=True, exist_ok=True)
    tmp = f.with_name(f".{f.name}.tmp")
    tmp.write_text(json.dumps(m, indent=1, default=float) + "\n")
    os.replace(tmp, f)
    return m


def _row(name: str, m: dict) -> str:
    c = m.get("coverage", {})
    cov = " / ".join(f"{100 * c[k]:.1f}" for k in ("68", "95", "99")) if c else "-"
    t = f"{m['train_s']:.0f}" if "train_s" in m else "-"
    us = f"{m['us_per_row']:.2f}" if "us_per_row" in m else "-"
    return (f"| {name} | {m['msll']:.3f} | {m.get('crps', float('nan')):.4f} | {m['mae']:.4f}"
            f" | {cov} | {t} | {us} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--estimators", nargs="+", default=["mdn", "nsf"])
    ap.add_argument("--max-epochs", type=int, default=200)
    ap.add_argument("--cache", type=Path, default=Path("runs/peers"),
                    help="folder keeping each finished NPE fit's figures (reused on rerun)")
    add_page_arguments(ap, "peers")
    args = ap.parse_args()
    args.runs = [p.absolute() for p in args.runs]
    args.cache = args.cache.absolute()
    check_page(args)
    lines = ["## The peer: sbi's NPE on the same rows", "",
             "Written by `python benchmarks/bench_peers.py "
             + shlex.join(sys.argv[1:]) + "`.", ""]

    def say(text: str) -> None:
        print(text, flush=True)
        lines.append(text)

    os.chdir(tempfile.mkdtemp(prefix="rfe-peers-"))  # sbi writes sbi-logs/ into the cwd
    torch.set_num_threads(1)
    warnings.filterwarnings("ignore", module="sbi")
    for path in args.runs:
        run = load_run(path)
        metrics_file = path / "eval" / "metrics.json"
        if not metrics_file.is_file():
            raise SystemExit(f"{path}: no eval/metrics.json; run `rfe evaluate {path}` first")
        ev = json.loads(metrics_file.read_text())
        cfg = EvalConfig(max_rows=ev["config"]["max_rows"], seed=ev["config"]["seed"])
        rd = run_data(run)
        test = subset_rows(rd.test, cfg.max_rows, cfg.seed)
        mode = (rd.meta or {}).get("mu_mode", "discrete")
        say(f"\n### {path.name}: {mode} friction, {len(rd.train):,} training rows, "
            f"{len(test):,} test rows (seed {run.config['train']['seed']})\n")
        say("| method | MSLL | CRPS | MAE | coverage 68 / 95 / 99 | train s | us/row |")
        say("|---|---|---|---|---|---|---|")
        say(_row(f"ours ({run.config['guide']['guide']})", ev["test"]["mu"]))
        if "oracle" in ev:
            say(_row("oracle, noisy inputs", ev["oracle"]["mu"]))
        for est in args.estimators:
            say(_row(f"sbi NPE ({est})", _cached(
                args.cache, path, est, args.max_epochs,
                lambda est=est, run=run, rd=rd, test=test: npe(
                    run, rd.train, test, est, run.config["train"]["seed"], args.max_epochs))))
    if args.results is not None:
        write_section(args.results, args.section, "\n".join(lines))
        print(f"wrote the {args.section} section of {args.results}")


if __name__ == "__main__":
    main()
