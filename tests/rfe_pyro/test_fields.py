"""check_kinds: a frozen config's field of another kind than declared is refused by name."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from rfe_pyro.evaluation.evaluate import EvalConfig
from rfe_pyro.fields import check_kinds
from rfe_pyro.inference.estimate import EstimateConfig
from rfe_pyro.inference.fusion import FusionConfig
from rfe_pyro.inference.train_config import TrainConfig
from rfe_pyro.references.compare import ReferenceConfig
from rfe_pyro.simulation.dataset import SimConfig
from rfe_pyro.simulation.trailer import TrailerConfig


@dataclasses.dataclass(frozen=True)
class _Toy:
    count: int = 3
    rate: float = 0.5
    on: bool = False
    name: str = "a"
    limit: int | None = None
    parts: tuple[int, ...] = (1,)  # not a simple type: left to its own checks

    def __post_init__(self) -> None:
        check_kinds(self)


def test_values_of_their_kind_pass_numpy_scalars_included() -> None:
    _Toy()
    _Toy(count=np.int64(4), rate=2, on=np.True_, limit=7, parts=("anything",))
    _Toy(rate=np.float32(0.25), limit=None, name=Path("tires/front.tir"))  # a path is text
    SimConfig(tire_front=Path("front.tir"))  # as a notebook gives it (read when simulating)


@pytest.mark.parametrize(("field", "value", "says"), [
    ("count", "3", "a whole number, got '3'"), ("count", 3.5, "a whole number, got 3.5"),
    ("count", True, "a whole number, got True"), ("rate", "0.5", "a number, got '0.5'"),
    ("rate", False, "a number, got False"), ("on", 1, "true or false, got 1"),
    ("name", 7, "text, got 7"), ("limit", 2.0, "a whole number or None, got 2.0"),
])
def test_another_kind_is_refused_by_class_and_field(field: str, value: object,
                                                    says: str) -> None:
    with pytest.raises(ValueError, match=rf"^_Toy\.{field} must be {says}$".replace("(", r"\(")):
        _Toy(**{field: value})


@pytest.mark.parametrize(("config", "field", "value"), [
    (TrainConfig, "steps", "100"), (TrainConfig, "lr", "1e-3"), (EstimateConfig, "chunk_rows", 1e5),
    (FusionConfig, "grid", 100.5), (FusionConfig, "temper", "0.03"), (EvalConfig, "oracle", 0),
    (ReferenceConfig, "points", 200.0), (SimConfig, "rate", "100"), (TrailerConfig, "sweeps", 2.5),
])
def test_every_config_checks_its_fields(config: type, field: str, value: object) -> None:
    config()  # its defaults pass
    with pytest.raises(ValueError, match=rf"^{config.__name__}\.{field} must be "):
        config(**{field: value})


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf"), np.float32("nan")])
def test_a_number_that_is_nan_or_infinite_is_refused(value: float) -> None:
    # NaN passed every range check (a comparison with it is false): TrainConfig(lr=nan),
    # NormalPrior(loc=nan) or NoiseModel(force_std=nan) were taken (stop 57)
    with pytest.raises(ValueError, match=r"^_Toy\.rate must be a finite number, got "):
        _Toy(rate=value)


@pytest.mark.parametrize(("config", "field"), [
    (TrainConfig, "lr"), (TrainConfig, "supervised_weight"), (TrailerConfig, "speed"),
    ("models.priors.NormalPrior", "loc"), ("models.priors.BetaPrior", "a"),
    ("models.priors.LabelSigma", "kappa_ref"), ("models.likelihoods.StudentTLikelihood", "df"),
    ("rfe_pyro.simulation.dataset.NoiseModel", "force_std"),
    ("rfe_pyro.simulation.vehicle.VehicleParams", "mass"),
])
def test_every_config_and_part_refuses_nan_and_infinity(config, field: str) -> None:
    import importlib

    if isinstance(config, str):
        module, name = config.rsplit(".", 1)
        config = getattr(importlib.import_module(module), name)
    config()
    for bad in (float("nan"), float("inf")):
        with pytest.raises(ValueError, match=rf"\.{field} must be a finite number"):
            config(**{field: bad})
