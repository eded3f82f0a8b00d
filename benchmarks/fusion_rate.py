"""The fused estimates at other sample rates: the filter's ``temper`` is the share of
independent samples at ``FusionConfig.temper_rate_hz`` (100 Hz) and scales with a
sequence's step, so that the evidence gathered per second does not grow with the logger's
rate. This script scores both readings on logs of the same maneuvers at several rates:
the power per sample as at 100 Hz whatever the rate (before stop 51; here
``temper_rate_hz`` set to the log's own rate), and per second (the default).

Per run and log: per-sample MAE and 90 % coverage, then for each reading the fused MAE, 90 %
coverage and median fused sd, default filter settings (`--fuse wheel`).

Run: .venv/bin/python benchmarks/fusion_rate.py --run RUN LOG [LOG ...] [--run RUN LOG ...]
        [--results docs/results.md --section "fusion rate"] [--figure docs/img/fusion_rate.png]

``--figure``: the first run's first sequence (run and wheel) of each log, fused both ways
(:func:`rfe_pyro.plots.field.plot_fused_by_rate`).

LOG: the test split of `rfe simulate --rate HZ` (e.g. 10, 100 and 1000 Hz, the run's own
seed); its rate is read from the dataset's meta.json.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import pandas as pd
import torch
from _page import add_page_arguments, check_page, write_page  # the helper beside this script

from rfe_pyro.inference.estimate import EstimateConfig, estimate_log
from rfe_pyro.inference.fusion import FusionConfig
from rfe_pyro.inference.workflow import load_run

_READINGS = ("tempered per sample (before)", "tempered per second (default)")


def _fused(run, log: Path, config: FusionConfig, out: Path,
           ) -> tuple[dict, float, pd.DataFrame]:
    """The summary, the median fused sd and the first sequence's rows."""
    observe = tuple(run.config["model"]["observe"])
    s = estimate_log(run.model, run.guide, log, out, observe, EstimateConfig(fusion=config))
    est = pd.read_parquet(out)
    first = (est["run_id"] == est["run_id"].iloc[0]) & (est["wheel"] == est["wheel"].iloc[0])
    return s.to_dict(), float(est["mu_fused_sd"].median()), est[first]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", nargs="+", action="append", required=True, metavar="RUN LOG",
                    help="a run folder of rfe train and its logs (test splits with mu)")
    add_page_arguments(ap, "fusion rate")
    ap.add_argument("--figure", type=Path, help="write the first run's sequences here (.png; "
                    "an existing file only with --force)")
    args = ap.parse_args()
    check_page(args)
    if args.figure is not None and args.figure.exists() and not args.force:
        raise SystemExit(f"--figure {args.figure}: exists; pass --force to replace it")
    panels = {}
    torch.set_num_threads(1)
    lines = ["| run | log | rate (Hz) | rows | per sample: MAE | per sample: 90 % coverage (%) "
             "| per sample power: fused MAE | fused 90 % coverage (%) | fused median sd | per "
             "second (default): fused MAE | fused 90 % coverage (%) | fused median sd |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "est.parquet"
        for run_dir, *logs in args.run:
            run = load_run(run_dir)
            for log in map(Path, logs):
                rate = float(json.loads((log.parent / "meta.json").read_text())["rate_hz"])
                old, old_sd, old_seq = _fused(run, log, FusionConfig(temper_rate_hz=rate), out)
                new, new_sd, new_seq = _fused(run, log, FusionConfig(), out)
                if run_dir == args.run[0][0]:
                    panels[(f"{rate:g} Hz", _READINGS[0])] = old_seq
                    panels[(f"{rate:g} Hz", _READINGS[1])] = new_seq
                lines.append(
                    f"| {run_dir} (seed {run.config['train']['seed']}) | {log.parent.name}/"
                    f"{log.name} | {rate:g} | {new['rows']:,} | {new['mae']:.3f} | "
                    f"{100 * new['coverage_90']:.1f} | {old['fused_mae']:.3f} | "
                    f"{100 * old['fused_coverage_90']:.1f} | {old_sd:.3f} | "
                    f"{new['fused_mae']:.3f} | {100 * new['fused_coverage_90']:.1f} | "
                    f"{new_sd:.3f} |")
                print(lines[-1], flush=True)
    about = (": the same maneuvers logged at each rate; \"per sample power\" tempers every "
             "sample as the defaults were chosen at 100 Hz (the reading before stop 51), "
             "\"per second\" scales the temper with the sequence's step (the default).")
    write_page(args, "Fusion at other sample rates", about, lines)
    if args.figure is not None:
        from rfe_pyro.data.validation import atomic_path
        from rfe_pyro.plots.field import plot_fused_by_rate

        with atomic_path(args.figure) as tmp:
            plot_fused_by_rate(panels).savefig(tmp, format="png", dpi=110)
        print(f"wrote {args.figure}")


if __name__ == "__main__":
    main()
