"""The L2 baseline trained beside the fit in a process of its own: the same bytes and the same
global stream afterwards as trained after the fit, its errors raised here, and no process
left behind when the fit fails."""

from __future__ import annotations

import multiprocessing as mp
from pathlib import Path

import pandas as pd
import pytest
import torch

from guides import GuideSpec
from models import ModelSpec
from rfe_pyro import train_run
from rfe_pyro.inference import baseline, workflow
from rfe_pyro.inference.baseline import DeterministicEstimator, baseline_beside
from rfe_pyro.inference.runs import without_timing
from rfe_pyro.inference.train_config import TrainConfig, TrainingError
from rfe_pyro.nets import Normalizer
from tests.helpers import synthetic

_CONFIG = TrainConfig(steps=40, batch_size=128, val_every=10, lr=3e-3, progress=False)


def _frame() -> pd.DataFrame:
    d = synthetic(1024, runs=8)
    return pd.DataFrame({"kappa": d.inputs[:, 0], "alpha": d.inputs[:, 1], "Fz": d.inputs[:, 2],
                         "Fx": d.obs[:, 0], "Fy": d.obs[:, 1], "mu": d.mu, "run_id": d.run_id})


def test_the_baseline_beside_the_fit_gives_the_bytes_it_gives_after_it(tmp_path: Path) -> None:
    df, runs, after = _frame(), {}, {}
    for workers in (1, 2):
        runs[workers] = train_run(df, tmp_path / f"w{workers}", ModelSpec(), GuideSpec(),
                                  _CONFIG, workers=workers)
        after[workers] = torch.rand(3)  # where the run left the global stream
    one, two = (runs[w].history["baseline"] for w in (1, 2))
    assert one["beside"] is False and two["beside"] is True  # it did run in its own process
    for name in ("model.pt", "guide.pt", "baseline.pt"):
        assert (tmp_path / "w1" / name).read_bytes() == (tmp_path / "w2" / name).read_bytes()
    assert without_timing(one) == without_timing(two) and len(one["val_mse"]) == 4
    assert torch.equal(after[1], after[2])


@pytest.mark.parametrize("stop", [TrainingError("diverged"), KeyboardInterrupt()])
def test_a_fit_that_stops_stops_the_baseline_beside_it(tmp_path: Path, monkeypatch,
                                                        stop: BaseException) -> None:
    seen = []

    def stopping_fit(*args, **kwargs):
        seen.append(len(mp.active_children()))  # the baseline's worker, training meanwhile
        raise stop

    monkeypatch.setattr(workflow, "fit", stopping_fit)
    with pytest.raises(type(stop)):
        train_run(_frame(), tmp_path / "run", ModelSpec(), GuideSpec(), _CONFIG, workers=2)
    assert seen == [1] and mp.active_children() == []
    assert not (tmp_path / "run").exists()


def _estimator(data) -> DeterministicEstimator:
    return DeterministicEstimator(Normalizer(2).fit(data.inputs, data.obs), (8,))


def test_the_rows_beside_the_fit_stay_in_this_process_memory() -> None:
    # sent as the pool pickles tensors, they moved into shared memory while the fit read
    # them: a CI run's fit beside the baseline gave other weights than the fit after it
    data = synthetic(256, runs=4)
    tensors = (data.inputs, data.obs, data.mu)
    where = [t.untyped_storage().data_ptr() for t in tensors]
    with baseline_beside(_estimator(data), data, _CONFIG, beside=True) as finish:
        assert finish()["beside"] is True
    assert [t.untyped_storage().data_ptr() for t in tensors] == where
    assert not any(t.is_shared() for t in tensors)


def test_an_error_in_the_baseline_beside_the_fit_is_raised_here() -> None:
    data = synthetic(256, runs=4)
    data.mu[:] = float("nan")  # no labels: fit_deterministic refuses, in the worker
    with baseline_beside(_estimator(data), data, _CONFIG, beside=True) as finish:
        with pytest.raises(ValueError, match="needs ground-truth mu"):
            finish()
    assert mp.active_children() == []


def test_a_baseline_a_worker_cannot_rebuild_trains_here(monkeypatch) -> None:
    monkeypatch.setattr(baseline, "spawnable", lambda *modules: False)
    monkeypatch.setattr(baseline, "spawn_pool", lambda n: pytest.fail("no process"))
    data = synthetic(256, runs=4)
    with baseline_beside(_estimator(data), data, _CONFIG, beside=True) as finish:
        hist = finish()
    assert hist["beside"] is False and hist["steps_run"] == _CONFIG.steps


def test_histories_compare_without_their_timing_and_not_without_their_values() -> None:
    a = {"seconds": 1.0, "val_loss": [2.0], "baseline": {"seconds": 3.0, "beside": True},
         "guide_fit": {"starts": [{"seconds": 4.0, "best_val": 5.0}], "workers": 2}}
    b = {"seconds": 9.0, "val_loss": [2.0], "baseline": {"seconds": 8.0, "beside": False,
                                                         "waited": 0.1},
         "guide_fit": {"starts": [{"seconds": 7.0, "best_val": 5.0}], "workers": 1}}
    assert without_timing(a) == without_timing(b)
    b["guide_fit"]["starts"][0]["best_val"] = 5.5  # a value, nested in a list: still seen
    assert without_timing(a) != without_timing(b)
