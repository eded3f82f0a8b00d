"""The application layer: the one place in rfe_pyro that knows the concrete models and
guides. It turns specs into modules, trains a run and reloads one; the library below it
only ever receives a model and a guide as arguments.
"""

from __future__ import annotations

import dataclasses
import shutil
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from guides import GuideSpec, build_guide, guide_spec_from_dict
from models import ModelSpec, build_model

from ..baseline import DeterministicEstimator, fit_deterministic
from ..batch import TireData
from ..jsonio import json_dumps
from ..nets import Normalizer
from ..plots import plot_loss
from ..runs import LoadedRun, load_run, save_run
from ..tir import TireParams, parse_tir
from ..train import TrainConfig, TrainingError, fit

__all__ = ["build_modules", "train_run", "resume_run", "checkpoint_dir", "load_trained",
           "evaluate_run", "reference_run"]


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


def checkpoint_dir(out_dir: str | Path) -> Path:
    """Where an interrupted :func:`train_run` keeps its checkpoint: ``.NAME.checkpoint``
    beside the run (never inside a folder the user owns)."""
    import os

    out_dir = Path(os.path.abspath(out_dir))
    return out_dir.parent / f".{out_dir.name}.checkpoint"


def train_run(train: pd.DataFrame, out_dir: str | Path, model_spec: ModelSpec = ModelSpec(),
              guide_spec: GuideSpec = GuideSpec(), config: TrainConfig = TrainConfig(),
              tire: TireParams | None = None, tire_text: str | None = None,
              baseline: bool = True, data_info: dict | None = None, *, force: bool = False,
              data_file: str | Path | None = None, resume: bool = False,
              on_step=None) -> LoadedRun:
    """Fit normalizer, model, guide (and the L2 baseline) on ``train``; save to ``out_dir``.

    Every network is built under ``config.seed``, so one seed gives byte-identical weights.
    ``data_file``: the file ``train`` was read from, recorded by absolute path and SHA-256
    (with its dataset's test and meta files). ``out_dir`` must be new, empty or, with
    ``force``, an earlier run; it is replaced only when the new run is complete. A checkpoint
    is kept beside it while training (see :func:`checkpoint_dir`); ``resume`` continues from
    it. Raises :class:`~rfe_pyro.train.TrainingError` for a diverged fit (nothing written).
    """
    import pyro
    import torch

    from .. import __version__
    from ..outputs import building, check_target
    from ..provenance import record_data
    from ..train import load_checkpoint

    out_dir = Path(out_dir)
    check_target(out_dir, "run", force)
    data = TireData.from_frame(train, model_spec.observe)
    info = dict(data_info or {})
    if data_file is not None:
        info.update(record_data(data_file, out_dir))
    cfg = {
        "model": dataclasses.asdict(model_spec), "guide": dataclasses.asdict(guide_spec),
        "train": dataclasses.asdict(config), "baseline": baseline,
        "data": {"rows": len(data), **info},
        "tire": None if tire is None else {"file": Path(tire.source).name,
                                           "sha256": tire.sha256},
        "versions": {"rfe_pyro": __version__, "torch": torch.__version__,
                     "pyro": pyro.__version__},
    }
    ckpt_dir = checkpoint_dir(out_dir)
    blob = None
    if resume:
        blob = load_checkpoint(ckpt_dir / "checkpoint.pt")
    torch.manual_seed(config.seed)  # the networks' initial weights come from the seed
    pyro.set_rng_seed(config.seed)
    model, guide, est = build_modules(cfg, tire=tire)
    model.normalizer.fit(data.inputs, data.obs)
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    (ckpt_dir / "run.json").write_text(json_dumps(
        {"config": cfg, "force": force,
         "tire_path": None if tire is None else str(Path(tire.source).absolute())}) + "\n")
    try:
        history = fit(model, guide, data, config, checkpoint=ckpt_dir / "checkpoint.pt",
                      resume=blob, on_step=on_step).to_dict()
    except TrainingError:
        shutil.rmtree(ckpt_dir, ignore_errors=True)  # a diverged fit is nothing to resume
        raise
    except KeyboardInterrupt:
        if not (ckpt_dir / "checkpoint.pt").is_file():  # stopped before the first checkpoint
            shutil.rmtree(ckpt_dir, ignore_errors=True)
        raise
    if est is not None:
        history["baseline"] = fit_deterministic(est, data, config)
    fig = plot_loss(history)
    if tire is not None and tire_text is None:
        tire_text = Path(tire.source).read_text()
    with building(out_dir, "run", force, command="rfe train") as tmp:
        save_run(tmp, config=cfg, model=model, guide=guide, baseline=est, history=history,
                 tire_text=tire_text if model_spec.decoder != "mlp" else None,
                 figures={"loss.png": fig})
    shutil.rmtree(ckpt_dir, ignore_errors=True)
    return load_trained(out_dir)


def resume_run(out_dir: str | Path, train: pd.DataFrame | None = None,
               on_step=None) -> LoadedRun:
    """Continue an interrupted :func:`train_run` from its last checkpoint; the result
    equals an uninterrupted run with the same seed. ``train``: the training table, needed
    only when the run was not trained from a file."""
    import json

    from ..data_io import load_table
    from ..provenance import resolve_data
    from ..runs import CheckpointError
    from ..tir import read_tir

    ckpt = checkpoint_dir(out_dir)
    if not (ckpt / "checkpoint.pt").is_file() or not (ckpt / "run.json").is_file():
        raise CheckpointError(f"{out_dir}: no checkpoint to resume from (looked in {ckpt}); "
                              "start the training again")
    saved = json.loads((ckpt / "run.json").read_text())
    cfg = saved["config"]
    mspec = ModelSpec.from_dict(cfg["model"])
    src = resolve_data(cfg["data"], out_dir, "train")
    if train is None:
        if src is None:
            raise CheckpointError(f"{out_dir}: the run was trained on a table, not a file; "
                                  "pass the same table to resume_run")
        train = load_table(src, cfg["data"].get("columns"),
                           ("kappa", "alpha", "Fz", *mspec.observe, "mu"),
                           cfg["data"].get("alpha_unit", "rad"))
    tire = read_tir(saved["tire_path"]) if saved.get("tire_path") else None
    keep = {k: cfg["data"][k] for k in ("columns", "alpha_unit") if k in cfg["data"]}
    return train_run(train, out_dir, mspec, guide_spec_from_dict(cfg["guide"]),
                     TrainConfig(**cfg["train"]), tire=tire, baseline=cfg["baseline"],
                     data_info=keep, force=saved["force"], data_file=src, resume=True,
                     on_step=on_step)


def load_trained(run_dir: str | Path) -> LoadedRun:
    """Reload a run written by :func:`train_run`, verified against its manifest."""
    return load_run(run_dir, build_modules)


@dataclass
class RunData:
    """The tables a saved run is scored on, with where they came from."""

    test: pd.DataFrame
    train: pd.DataFrame | None
    meta: dict | None
    folder: Path | None  # the dataset folder (for its copy of the simulator's tire)
    files: dict[str, dict]  # role -> {"path", "sha256", "bytes"}


def run_data(run: LoadedRun, data: str | Path | None = None, columns: dict | None = None,
             alpha_unit: str | None = None, require_mu: bool = True) -> RunData:
    """Load what ``run`` is evaluated on: by default the data it records (found from any
    working directory, refused if changed); else ``data`` (a dataset folder or one file,
    scored as test)."""
    import json

    from ..data_io import load_table
    from ..outputs import file_record
    from ..provenance import DATASET_FILES, resolve_data
    from ..validation import DataError

    observe = tuple(run.config["model"]["observe"])
    require = ("kappa", "alpha", "Fz", *observe, *(("mu",) if require_mu else ()))
    recorded = run.config["data"]
    columns = recorded.get("columns") if columns is None else columns
    unit = alpha_unit or recorded.get("alpha_unit", "rad")
    paths: dict[str, Path | None] = {}
    if data is None:
        for role in ("test", "train", "meta"):
            paths[role] = resolve_data(recorded, run.run_dir, role)
        if paths["test"] is None:
            raise DataError(f"{run.run_dir}: the run records no test data (it was trained on "
                            "a single file); give --data")
    elif Path(data).is_dir():
        for role, names in DATASET_FILES.items():
            paths[role] = next((Path(data) / n for n in names if (Path(data) / n).is_file()),
                               None)
        if paths["test"] is None:
            raise DataError(f"{data}: no test.parquet or test.csv in this folder")
    else:
        paths = {"test": Path(data), "train": None, "meta": None}

    def load(p: Path) -> pd.DataFrame:
        return load_table(p, columns, require, unit)

    meta = json.loads(paths["meta"].read_text()) if paths.get("meta") else None
    files = {r: {"path": str(p.absolute()), **file_record(p)} for r, p in paths.items() if p}
    folder = paths["test"].parent if meta is not None else None
    return RunData(load(paths["test"]), load(paths["train"]) if paths.get("train") else None,
                   meta, folder, files)


def evaluate_run(run_dir: str | Path, data: RunData, config=None,
                 out_dir: str | Path | None = None, force: bool = False):
    """Score a saved run on ``data`` (test, and train when present); with the simulator's
    meta (true tire from the dataset's copy, noise model) also the references. Writes
    metrics.json, report.md and the figures into ``out_dir`` (default RUN_DIR/eval),
    replacing an earlier evaluation only with ``force``. Returns (Evaluation, out, note):
    ``note`` says why there is no oracle, or is None."""
    from ..evaluate import EvalConfig, evaluate
    from ..outputs import building, check_target
    from ..plots.evaluation import (
        plot_calibration,
        plot_error_histogram,
        plot_force_bins,
        plot_slip_bins,
        plot_tire_fit,
    )
    from ..report import render_report

    out = Path(out_dir) if out_dir is not None else Path(run_dir) / "eval"
    check_target(out, "evaluation", force)
    run = load_trained(run_dir)
    cfg = config or EvalConfig()
    observe = tuple(run.config["model"]["observe"])
    frames = {"test": data.test} if data.train is None else {"train": data.train,
                                                             "test": data.test}
    tire = noise = None
    mu_mode = "discrete"
    note = None
    if data.meta is not None:
        noise, mu_mode = data.meta["noise"], data.meta.get("mu_mode", "discrete")
        tire, note = true_tire(data.meta, data.folder, Path(run_dir))
    elif cfg.oracle:
        note = "the data have no simulator meta.json, so the true tire and noise are unknown"
    ev = evaluate(run.model, run.guide, run.baseline, frames, observe, tire, noise, mu_mode,
                  cfg)
    ev.metrics["data"] = data.files
    if note is not None:
        ev.metrics["oracle_note"] = note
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
    with building(out, "evaluation", force, command="rfe evaluate") as tmp:
        for name, fig in figs.items():
            fig.savefig(tmp / name, dpi=100)
        (tmp / "metrics.json").write_text(json_dumps(ev.metrics, indent=2) + "\n")
        (tmp / "report.md").write_text(render_report(ev.metrics, f"Evaluation of {run_dir}",
                                                     list(figs)))
    _close(figs)
    return ev, out, note


def _close(figs: dict) -> None:
    import matplotlib.pyplot as plt

    for fig in figs.values():
        plt.close(fig)


def true_tire(meta: dict, folder: Path | None, run_dir: Path):
    """(the simulator's tire, None) found by SHA-256 among the dataset's copy, the shipped
    tire and the run's; or (None, the reason)."""
    from ..tir import default_tire_path, read_tir

    want = meta["tire_front"]["sha256"]
    if meta.get("tire_rear", {}).get("sha256", want) != want:
        return None, ("front and rear tires differ; the per-row oracle for two tires is not "
                      "implemented")
    cands = [default_tire_path(), run_dir / "tire.tir"]
    if folder is not None and meta["tire_front"].get("copy"):
        cands.insert(0, folder / meta["tire_front"]["copy"])
    for cand in cands:
        if Path(cand).is_file() and read_tir(cand).sha256 == want:
            return read_tir(cand), None
    return None, (f"the simulator's tire {meta['tire_front']['file']} (SHA-256 "
                  f"{want[:12]}...) is not in the dataset folder, the package or the run; "
                  "simulate again with this version (it copies the tire)")


def reference_run(run_dir: str | Path, data: pd.DataFrame, config=None, *,
                  out_dir: str | Path | None = None, force: bool = False,
                  data_files: dict | None = None) -> tuple[dict, Path]:
    """NUTS, quadrature and VI on a subset of ``data`` for a saved run; writes ``out_dir``
    (default RUN_DIR/reference/: metrics.json, netCDF, figures, report.md), replacing an
    earlier reference only with ``force``."""
    import arviz as az

    from guides import PerRowGuide

    from ..outputs import building, check_target
    from ..plots.reference import plot_gaps_khat, plot_intervals, plot_sbc
    from ..vi_check import ReferenceConfig, compare_to_references

    out = Path(out_dir) if out_dir is not None else Path(run_dir) / "reference"
    check_target(out, "reference", force)
    run = load_trained(run_dir)
    cfg = config or ReferenceConfig()
    td = TireData.from_frame(data, tuple(run.config["model"]["observe"]))
    metrics, arr = compare_to_references(
        run.model, run.guide, td, lambda n, loc, scale: PerRowGuide(n, loc, scale), cfg)
    if data_files is not None:
        metrics["data"] = data_files
    nuts = arr["nuts"].samples.reshape(-1, metrics["points"])
    figs = {
        "intervals.png": plot_intervals(arr["inputs"], nuts, arr["vi_loc"], arr["vi_scale"],
                                        arr["exact"].mean),
        "gaps_khat.png": plot_gaps_khat(arr["inputs"], arr["gaps"].amortization,
                                        arr["gaps"].approximation, arr["psis"].khat),
        "sbc.png": plot_sbc(arr["sbc"].ranks, arr["sbc"].num_draws, arr["sbc"].z,
                            arr["sbc"].contraction),
    }
    both = az.summary(arr["nuts"].idata, var_names=["mu"]).head(8)
    vi = az.summary(arr["vi_idata"], var_names=["mu"], kind="stats").head(8)
    with building(out, "reference", force, command="rfe reference") as tmp:
        arr["nuts"].idata.to_netcdf(str(tmp / "nuts.nc"))
        arr["vi_idata"].to_netcdf(str(tmp / "vi.nc"))
        for name, fig in figs.items():
            fig.savefig(tmp / name, dpi=100)
        (tmp / "metrics.json").write_text(json_dumps(metrics, indent=2) + "\n")
        (tmp / "report.md").write_text(_reference_report(metrics, both, vi, list(figs)))
    _close(figs)
    return metrics, out


def _reference_report(m: dict, nuts_summary, vi_summary, figs: list[str]) -> str:
    from ..report import data_table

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
        *data_table(m.get("data", {})),
        "## ArviZ summaries (first rows)", "", "NUTS (`nuts.nc`):", "",
        "```\n" + str(nuts_summary) + "\n```",
        "", "VI (`vi.nc`):", "", "```\n" + str(vi_summary) + "\n```", "", "## Figures", "",
        *[f"![{f}]({f})" for f in figs], ""]
    return "\n".join(lines)
