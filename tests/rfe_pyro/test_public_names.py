"""Every module's ``__all__`` names what it defines or imports: a name that moved to another
module (as ``svi``'s parts did to ``train_config``, ``losses``, ``refit``...) must leave the
old module's list, or ``from module import *`` and the docs point at nothing."""

from __future__ import annotations

import importlib
import pkgutil
import types

import pytest

PACKAGES = ("rfe_pyro", "models", "guides")


def stale_exports(module: types.ModuleType) -> list[str]:
    """The names ``module.__all__`` lists that the module does not have."""
    return [n for n in getattr(module, "__all__", ()) if not hasattr(module, n)]


def _modules() -> list[str]:
    names = []
    for pkg in PACKAGES:
        root = importlib.import_module(pkg)
        names.append(pkg)
        names += [m.name for m in pkgutil.walk_packages(root.__path__, pkg + ".")
                  if not m.name.endswith("__main__")]  # __main__ runs the command
    return names


def test_a_stale_name_is_found_and_a_present_one_is_not() -> None:
    m = types.ModuleType("m")
    m.here = 1
    m.__all__ = ["here", "moved_away"]
    assert stale_exports(m) == ["moved_away"]
    m.__all__ = ["here"]
    assert stale_exports(m) == []


@pytest.mark.parametrize("name", _modules())
def test_every_listed_name_exists(name: str) -> None:
    assert stale_exports(importlib.import_module(name)) == [], name


def test_the_training_api_keeps_its_public_faces() -> None:
    """What notebooks and the README import from ``svi`` (fit and its own signature) and the
    parts' new homes."""
    from rfe_pyro.inference import convergence, refit, svi, train_config

    assert svi.TrainConfig is train_config.TrainConfig
    assert svi.TrainingError is train_config.TrainingError
    assert svi.FitResult is convergence.FitResult
    assert {"fit", "TrainConfig", "FitResult", "TrainingError"} <= set(svi.__all__)
    assert callable(refit.fit_guide) and callable(svi.fit)
