"""The application layer: the one place in rfe_pyro that knows the concrete models and
guides. It turns specs into modules, trains a run and reloads one; the library below it
only ever receives a model and a guide as arguments.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pandas as pd

from guides import GuideSpec, build_guide, guide_spec_from_dict
from models import ModelSpec, build_model

from ..baseline import DeterministicEstimator, fit_deterministic
from ..batch import TireData
from ..nets import Normalizer
from ..plots import plot_loss
from ..runs import LoadedRun, load_run, save_run
from ..tir import TireParams, parse_tir
from ..train import TrainConfig, fit

__all__ = ["build_modules", "train_run", "load_trained", "evaluate_run", "reference_run"]


def build_modules(config: dict, run_dir: Path | None = None, tire: TireParams | None = None):
    """(model, guide, baseline or None) described by a run's ``config``, untrained."""
    spec = ModelSpec.from_dict(config["model"])
    gspec = guide_spec_from_dict(config["guide"])
    if tire is None and run_dir is not None and (Path(run_dir) / "tire.tir").exists():
        tire = parse_tir((Path(run_dir) / "tire.tir").read_text(), source="tire.tir")
    norm = Normalizer(len(spec.observe))
    model = build_model(spec, norm, tire)
    guide = build_guide(gspec, norm, model.prior, model.label_sigma,
                        num_rows=config["data"]["rows"])
    baseline = (DeterministicEstimator(norm, gspec.hidden, gspec.activation)
                if config.get("baseline") else None)
    return model, guide, baseline


def train_run(train: pd.DataFrame, out_dir: str | Path, model_spec: ModelSpec = ModelSpec(),
              guide_spec: GuideSpec = GuideSpec(), config: TrainConfig = TrainConfig(),
              tire: TireParams | None = None, tire_text: str | None = None,
              baseline: bool = True, data_info: dict | None = None) -> LoadedRun:
    """Fit normalizer, model, guide (and the L2 baseline) on ``train``; save to ``out_dir``."""
    import pyro
    import torch

    from .. import __version__

    data = TireData.from_frame(train, model_spec.observe)
    cfg = {
        "model": dataclasses.asdict(model_spec), "guide": dataclasses.asdict(guide_spec),
        "train": dataclasses.asdict(config), "baseline": baseline,
        "data": {"rows": len(data), **(data_info or {})},
        "tire": None if tire is None else {"file": Path(tire.source).name,
                                           "sha256": tire.sha256},
        "versions": {"rfe_pyro": __version__, "torch": torch.__version__,
                     "pyro": pyro.__version__},
    }
    model, guide, est = build_modules(cfg, tire=tire)
    model.normalizer.fit(data.inputs, data.obs)
    history = fit(model, guide, data, config).to_dict()
    if est is not None:
        history["baseline"] = fit_deterministic(est, data, config)
    fig = plot_loss(history)
    if tire is not None and tire_text is None:
        tire_text = Path(tire.source).read_text()
    save_run(out_dir, config=cfg, model=model, guide=guide, baseline=est, history=history,
             tire_text=tire_text if model_spec.decoder != "mlp" else None,
             figures={"loss.png": fig})
    return load_trained(out_dir)


def load_trained(run_dir: str | Path) -> LoadedRun:
    """Reload a run written by :func:`train_run`, verified against its manifest."""
    return load_run(run_dir, build_modules)


def evaluate_run(run_dir: str | Path, test: pd.DataFrame, train: pd.DataFrame | None = None,
                 meta: dict | None = None, config=None, out_dir: str | Path | None = None):
    """Score a saved run on ``test`` (and ``train``); with the simulator's ``meta`` (true
    tire by SHA-256 from the shipped or run tire, noise model) also the references. Writes
    metrics.json, report.md and the figures into ``out_dir`` (default RUN_DIR/eval)."""
    import json

    from ..evaluate import EvalConfig, evaluate
    from ..plots.evaluation import (
        plot_calibration,
        plot_error_histogram,
        plot_force_bins,
        plot_slip_bins,
        plot_tire_fit,
    )
    from ..report import render_report

    run = load_trained(run_dir)
    observe = tuple(run.config["model"]["observe"])
    frames = {"test": test} if train is None else {"train": train, "test": test}
    tire = noise = None
    mu_mode = "discrete"
    if meta is not None:
        noise, mu_mode = meta["noise"], meta.get("mu_mode", "discrete")
        tire = _true_tire(meta, Path(run_dir))
    ev = evaluate(run.model, run.guide, run.baseline, frames, observe, tire, noise, mu_mode,
                  config or EvalConfig())
    out = Path(out_dir) if out_dir is not None else Path(run_dir) / "eval"
    out.mkdir(parents=True, exist_ok=True)
    t = ev.rows["test"]
    curves = {"amortized VI": ev.metrics["test"]["mu"]["calibration_curve"]}
    for key, name in (("oracle", "oracle (noisy inputs)"), ("grid", "discrete Bayes")):
        if key in ev.metrics:
            curves[name] = ev.metrics[key]["mu"]["calibration_curve"]
    figs = {"fig4_slip_bins.png": plot_slip_bins(t),
            "fig5_force_bins.png": plot_force_bins(t, observe),
            "fig6_error_hist.png": plot_error_histogram(t),
            "fig9_tire_fit.png": plot_tire_fit(run.model, t),
            "calibration.png": plot_calibration(curves)}
    for name, fig in figs.items():
        fig.savefig(out / name, dpi=100)
    (out / "metrics.json").write_text(json.dumps(ev.metrics, indent=2) + "\n")
    (out / "report.md").write_text(render_report(ev.metrics, f"Evaluation of {run_dir}",
                                                 list(figs)))
    return ev, out


def _true_tire(meta: dict, run_dir: Path):
    """The simulator's tire, found by its SHA-256 among the shipped tire and the run's."""
    from ..tir import default_tire_path, read_tir

    want = meta["tire_front"]["sha256"]
    if meta.get("tire_rear", {}).get("sha256", want) != want:
        return None  # front and rear differ: the per-row oracle is not implemented for that
    for cand in (default_tire_path(), run_dir / "tire.tir"):
        if Path(cand).exists() and read_tir(cand).sha256 == want:
            return read_tir(cand)
    return None


def reference_run(run_dir: str | Path, data: pd.DataFrame, config=None) -> tuple[dict, Path]:
    """NUTS, quadrature and VI on a subset of ``data`` for a saved run; writes
    RUN_DIR/reference/ (metrics.json, netCDF, figures, report.md)."""
    import json

    import arviz as az

    from guides import PerRowGuide

    from ..plots.reference import plot_gaps_khat, plot_intervals, plot_sbc
    from ..vi_check import ReferenceConfig, compare_to_references

    run = load_trained(run_dir)
    cfg = config or ReferenceConfig()
    td = TireData.from_frame(data, tuple(run.config["model"]["observe"]))
    metrics, arr = compare_to_references(
        run.model, run.guide, td, lambda n, loc, scale: PerRowGuide(n, loc, scale), cfg)
    out = Path(run_dir) / "reference"
    out.mkdir(parents=True, exist_ok=True)
    arr["nuts"].idata.to_netcdf(str(out / "nuts.nc"))
    arr["vi_idata"].to_netcdf(str(out / "vi.nc"))
    nuts = arr["nuts"].samples.reshape(-1, metrics["points"])
    figs = {
        "intervals.png": plot_intervals(arr["inputs"], nuts, arr["vi_loc"], arr["vi_scale"],
                                        arr["exact"].mean),
        "gaps_khat.png": plot_gaps_khat(arr["inputs"], arr["gaps"].amortization,
                                        arr["gaps"].approximation, arr["psis"].khat),
        "sbc.png": plot_sbc(arr["sbc"].ranks, arr["sbc"].num_draws, arr["sbc"].z,
                            arr["sbc"].contraction),
    }
    for name, fig in figs.items():
        fig.savefig(out / name, dpi=100)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    both = az.summary(arr["nuts"].idata, var_names=["mu"]).head(8)
    vi = az.summary(arr["vi_idata"], var_names=["mu"], kind="stats").head(8)
    (out / "report.md").write_text(_reference_report(metrics, both, vi, list(figs)))
    return metrics, out


def _reference_report(m: dict, nuts_summary, vi_summary, figs: list[str]) -> str:
    n, v, g = m["nuts"], m["vi_vs_nuts"], m["gap"]
    lines = [
        "# VI vs NUTS vs exact", "",
        f"{m['points']} rows spanning excitation and friction; the trained model fixed.", "",
        "| check | value |", "|---|---|",
        f"| NUTS r_hat max (share of rows > 1.01) | {n['rhat_max']:.3f} "
        f"({n['rhat_share_above_1_01']:.1%}) |",
        f"| NUTS ESS bulk / tail min | {n['ess_bulk_min']:.0f} / {n['ess_tail_min']:.0f} |",
        f"| NUTS divergences | {n['divergences']} |",
        f"| NUTS step sizes | {', '.join(f'{s:.3g}' for s in n['step_sizes'])} |",
        f"| NUTS vs exact: W1 / sd max, median (share > 0.05) | "
        f"{m['nuts_vs_exact']['w1_over_sd_max']:.3f}, "
        f"{m['nuts_vs_exact']['w1_over_sd_median']:.3f} "
        f"({m['nuts_vs_exact']['w1_over_sd_share_above_0_05']:.1%}) |",
        f"| exact posterior: share of rows with > 1 % mass outside mu in [0, 1.5] | "
        f"{m['exact']['rows_with_mass_outside_0_1p5_above_1pct']:.1%} |",
        f"| VI vs NUTS: median mean diff / sd | {v['mean_diff_over_sd_median']:.3f} |",
        f"| VI vs NUTS: median sd ratio | {v['sd_ratio_median']:.3f} |",
        f"| VI vs exact: median W1 / sd, mean KL(q\\|\\|p) | "
        f"{m['vi_vs_exact']['w1_over_sd_median']:.3f}, {m['vi_vs_exact']['kl_mean']:.3f} |",
        f"| amortization gap (mean, nats) | {g['amortization_mean']:.3f} |",
        f"| approximation gap (mean, nats) | {g['approximation_mean']:.3f} |",
        f"| PSIS share k-hat > 0.7 | {m['psis']['khat_share_above_0_7']:.1%} |",
        f"| SBC chi2 p-value | {m['sbc']['pvalue']:.3g} |",
        f"| seconds per row: NUTS / VI | {n['seconds_per_row']:.3g} / "
        f"{m['vi']['seconds_per_row']:.2g} |", "",
        "Checks: " + "; ".join(f"{k}: {val}" for k, val in m["checks"].items()), "",
        "## ArviZ summaries (first rows)", "", "NUTS (`nuts.nc`):", "",
        "```\n" + str(nuts_summary) + "\n```",
        "", "VI (`vi.nc`):", "", "```\n" + str(vi_summary) + "\n```", "", "## Figures", "",
        *[f"![{f}]({f})" for f in figs], ""]
    return "\n".join(lines)
