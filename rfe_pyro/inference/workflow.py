"""Train, resume and reload runs: the one place below the CLI that turns part names into
modules (through the registries in ``models`` and ``guides``). Public as
``rfe_pyro.train_run`` and ``rfe_pyro.load_run``; everything else in rfe_pyro receives a
model and a guide as arguments.
"""

from __future__ import annotations

import dataclasses
import shutil
from contextlib import nullcontext
from pathlib import Path

import pandas as pd
import torch

from guides import GuideSpec, build_guide, guide_spec_from_dict
from models import ModelSpec, build_model
from rfe_pyro.data.jsonio import json_dumps
from rfe_pyro.data.row_keys import TrainingRows
from rfe_pyro.data.state_range import StateRange
from rfe_pyro.data.tensors import TireData
from rfe_pyro.inference.baseline import DeterministicEstimator, baseline_beside
from rfe_pyro.inference.runs import LoadedRun, read_run, save_run
from rfe_pyro.inference.svi import fit
from rfe_pyro.inference.train_config import TrainConfig, TrainingError
from rfe_pyro.nets import Normalizer
from rfe_pyro.physics.tir import TireParams, parse_tir
from rfe_pyro.plots import plot_loss

__all__ = ["build_modules", "train_run", "resume_run", "checkpoint_dir", "load_run",
           "training_table", "run_state_range", "run_field_baseline", "training_file"]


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
    baseline = None
    if config.get("baseline"):
        # under its own seed: the same baseline whichever guide or decoder came before it
        with torch.random.fork_rng():
            torch.manual_seed(config["train"]["seed"])
            baseline = DeterministicEstimator(norm, gspec.hidden, gspec.activation)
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
              on_step=None, workers: int = 1) -> LoadedRun:
    """Fit normalizer, model, guide (and the L2 baseline) on ``train``; save to ``out_dir``.

    Every network is built under ``config.seed``, so one seed gives byte-identical weights.
    ``data_file``: the file ``train`` was read from, recorded by absolute path and SHA-256
    (with its dataset's test and meta files). ``out_dir`` must be new, empty or, with
    ``force``, an earlier run; it is replaced only when the new run is complete. A checkpoint
    is kept beside it while training (see :func:`checkpoint_dir`); ``resume`` continues from
    it. ``workers``: processes this run may use, the same bytes with any number: the
    guide's refit starts side by side (see :func:`~rfe_pyro.inference.refit.fit_guide`)
    and, with more than one, the L2 baseline trained beside the fit
    (:func:`~rfe_pyro.inference.baseline.baseline_beside`). Raises
    :class:`~rfe_pyro.train.TrainingError` for a diverged fit (nothing written).
    """
    import pyro

    from rfe_pyro._version import __version__
    from rfe_pyro.data.outputs import building, check_target
    from rfe_pyro.data.provenance import cpu_capability, record_data
    from rfe_pyro.inference.checkpoint import load_checkpoint
    from rfe_pyro.inference.prior_fit import check_maneuvers
    from rfe_pyro.inference.svi import check_labels, check_prior_calibration

    out_dir = Path(out_dir)
    check_target(out_dir, "run", force)
    data = TireData.from_frame(train, model_spec.observe)
    check_labels(data, config)  # before anything is written
    info = dict(data_info or {})
    if data_file is not None:
        info.update(record_data(data_file, out_dir))
    cfg = {
        "model": dataclasses.asdict(model_spec), "guide": dataclasses.asdict(guide_spec),
        "train": dataclasses.asdict(config), "baseline": baseline,
        # the box of states the guide is checked over: what rfe estimate flags rows beyond
        "data": {"rows": len(data), **_unlabelled(data), **info,
                 "states": StateRange.of_frame(train).to_dict()},
        "tire": None if tire is None else {"file": Path(tire.source).name,
                                           "sha256": tire.sha256},
        "versions": {"rfe_pyro": __version__, "torch": torch.__version__,
                     "pyro": pyro.__version__, "cpu_capability": cpu_capability()},
    }
    ckpt_dir = checkpoint_dir(out_dir)
    blob = None
    if resume:
        blob = load_checkpoint(ckpt_dir / "checkpoint.pt")
    torch.manual_seed(config.seed)  # the networks' initial weights come from the seed
    pyro.set_rng_seed(config.seed)
    model, guide, est = build_modules(cfg, tire=tire)
    check_prior_calibration(model, config)  # before anything is written
    check_maneuvers(model.prior, data)
    model.normalizer.fit(data.inputs, data.obs)
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    (ckpt_dir / "run.json").write_text(json_dumps(
        {"config": cfg, "force": force,
         "tire_path": None if tire is None else str(Path(tire.source).absolute())}) + "\n")
    # the L2 baseline depends on its seed alone: with a core to spare it trains beside the fit
    with (baseline_beside(est, data, config, beside=workers > 1) if est is not None
          else nullcontext(None)) as baseline_history:
        try:
            history = fit(model, guide, data, config, checkpoint=ckpt_dir / "checkpoint.pt",
                          resume=blob, on_step=on_step, workers=workers).to_dict()
        except TrainingError:
            shutil.rmtree(ckpt_dir, ignore_errors=True)  # a diverged fit is nothing to resume
            raise
        except KeyboardInterrupt:
            if not (ckpt_dir / "checkpoint.pt").is_file():  # stopped before the first one
                shutil.rmtree(ckpt_dir, ignore_errors=True)
            raise
        if baseline_history is not None:
            history["baseline"] = baseline_history()
    history["field_baseline"] = _field_baseline(model, guide, train, cfg["train"],
                                                model_spec.observe)
    fig = plot_loss(history)
    if tire is not None and tire_text is None:
        tire_text = Path(tire.source).read_text()
    with building(out_dir, "run", force, command="rfe train") as tmp:
        save_run(tmp, config=cfg, model=model, guide=guide, baseline=est, history=history,
                 tire_text=tire_text if model_spec.decoder != "mlp" else None,
                 figures={"loss.png": fig})
    shutil.rmtree(ckpt_dir, ignore_errors=True)
    return load_run(out_dir)


def _unlabelled(data: TireData) -> dict[str, int]:
    """The training rows without ``mu`` (unlabelled rows: their ELBO only), where any."""
    n = int((~torch.isfinite(data.mu)).sum())
    return {"rows_without_mu": n} if n else {}


def _field_baseline(model, guide, train: pd.DataFrame, config: dict,
                    observe: tuple[str, ...]) -> dict | None:
    """The field checks' shares on the runs the training held out (what ``rfe estimate``
    quotes beside a log's); None where it held out none."""
    from rfe_pyro.inference.fusion_fit import validation_log
    from rfe_pyro.inference.log_warnings import run_baseline

    try:
        rows = validation_log(train, config)
    except ValueError:  # no validation runs: nothing held out to measure on
        return None
    return run_baseline(model, guide, rows, observe)


def resume_run(out_dir: str | Path, train: pd.DataFrame | None = None,
               on_step=None, workers: int = 1) -> LoadedRun:
    """Continue an interrupted :func:`train_run` from its last checkpoint; the result
    equals an uninterrupted run with the same seed. ``train``: the training table, needed
    only when the run was not trained from a file; ``workers`` as in :func:`train_run`."""
    import json

    from rfe_pyro.data.provenance import resolve_data
    from rfe_pyro.inference.runs import CheckpointError
    from rfe_pyro.physics.tir import read_tir

    ckpt = checkpoint_dir(out_dir)
    if not (ckpt / "checkpoint.pt").is_file() or not (ckpt / "run.json").is_file():
        if (Path(out_dir) / "manifest.json").is_file():  # a finished run keeps none
            raise CheckpointError(f"{out_dir}: a finished run, nothing to resume (its "
                                  "checkpoint goes once the run is written); evaluate or "
                                  "estimate with it, or train again into another --out")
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
        train = training_table(src, cfg["data"], ("kappa", "alpha", "Fz", *mspec.observe, "mu"))
    tire = read_tir(saved["tire_path"]) if saved.get("tire_path") else None
    keep = {k: cfg["data"][k] for k in ("columns", "alpha_unit", "wheel_columns")
            if k in cfg["data"]}
    return train_run(train, out_dir, mspec, guide_spec_from_dict(cfg["guide"]),
                     TrainConfig(**cfg["train"]), tire=tire, baseline=cfg["baseline"],
                     data_info=keep, force=saved["force"], data_file=src, resume=True,
                     on_step=on_step, workers=workers)


def load_run(run_dir: str | Path) -> LoadedRun:
    """Reload a run written by :func:`train_run`, verified against its manifest."""
    return read_run(run_dir, build_modules)


def training_table(src: str | Path, data: dict, require: tuple[str, ...],
                   time_unit: str = "s") -> pd.DataFrame:
    """A run's training file (or campaign of logs) read as ``rfe train`` read it: ``data``
    (its config's ``data``) gives the column map, the slip-angle unit and a wide log's
    layout (``wheel_columns``); a row without ``mu`` is an unlabelled row."""
    from rfe_pyro.data.campaign import load_training
    from rfe_pyro.data.wide import WheelColumns

    wide = data.get("wheel_columns")
    layout = None if wide is None else WheelColumns.from_dict(wide)
    return load_training(src, data.get("columns"), require, data.get("alpha_unit", "rad"),
                         time_unit, layout)


def training_file(run: LoadedRun) -> Path | None:
    """The run's training file as it recorded it, when found unchanged; None when the run
    records none, or it is gone or changed (what needs it then does without)."""
    from rfe_pyro.data.provenance import resolve_data
    from rfe_pyro.data.validation import DataError

    try:
        return resolve_data(run.config["data"], run.run_dir, "train")
    except DataError:
        return None


def run_training_rows(run: LoadedRun, train: pd.DataFrame | None = None
                      ) -> TrainingRows | None:
    """The rows ``run`` was trained on (:class:`~rfe_pyro.data.row_keys.TrainingRows` over
    the slips, load and observed forces), from ``train`` when given (its training table,
    loaded already) or its training file when found unchanged; None when neither is there."""
    data = run.config["data"]
    cols = ("kappa", "alpha", "Fz", *run.config["model"]["observe"])
    if train is None:
        if (src := training_file(run)) is None:
            return None
        train = training_table(src, data, cols)
    return TrainingRows.of_frame(train, cols)


def run_state_range(run: LoadedRun) -> StateRange | None:
    """The states ``run`` was trained on: as it records them (``config.json``'s
    ``data.states``, since stop 49) or, for an older run, from its training file when that is
    found unchanged; None when neither is there."""
    data = run.config["data"]
    if "states" in data:
        return StateRange.from_dict(data["states"])
    if (src := training_file(run)) is None:
        return None
    return StateRange.of_frame(training_table(src, data, ("kappa", "alpha", "Fz")))


def run_field_baseline(run: LoadedRun) -> dict | None:
    """What the field checks find on the runs ``run`` held out of its training (see
    :func:`rfe_pyro.inference.log_warnings.run_baseline`): as its history records it
    (``field_baseline``, since stop 52) or, for an older run, measured now on the validation
    runs of its training file when that is found unchanged (the same split and read-out, so
    the same figure; nothing is written into the run); None when neither is there."""
    if "field_baseline" in run.history:
        return run.history["field_baseline"]
    if (src := training_file(run)) is None:
        return None
    data, observe = run.config["data"], tuple(run.config["model"]["observe"])
    train = training_table(src, data, ("kappa", "alpha", "Fz", *observe))
    return _field_baseline(run.model, run.guide, train, run.config["train"], observe)
