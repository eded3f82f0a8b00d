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

__all__ = ["build_modules", "train_run", "load_trained"]


def build_modules(config: dict, run_dir: Path | None = None, tire: TireParams | None = None):
    """(model, guide, baseline or None) described by a run's ``config``, untrained."""
    spec = ModelSpec.from_dict(config["model"])
    gspec = guide_spec_from_dict(config["guide"])
    if tire is None and run_dir is not None and (Path(run_dir) / "tire.tir").exists():
        tire = parse_tir((Path(run_dir) / "tire.tir").read_text(), source="tire.tir")
    norm = Normalizer(len(spec.observe))
    model = build_model(spec, norm, tire)
    guide = build_guide(gspec, norm, model.prior.support, num_rows=config["data"]["rows"])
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
