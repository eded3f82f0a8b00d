"""The deterministic baseline of the paper's Fig. 6: the encoder's architecture, one output,
trained by L2 on ground-truth friction of the same rows."""

from __future__ import annotations

import copy
import dataclasses
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager

import torch
from torch import Tensor, nn
from tqdm.auto import tqdm

from rfe_pyro.data.schema import MU_LOC, MU_SCALE
from rfe_pyro.data.tensors import TireData
from rfe_pyro.inference.batches import Minibatches
from rfe_pyro.inference.convergence import EarlyStopping
from rfe_pyro.inference.train_config import TrainConfig
from rfe_pyro.nets import MLP, Normalizer
from rfe_pyro.processes import from_bytes, spawn_pool, spawnable, to_bytes

__all__ = ["DeterministicEstimator", "fit_deterministic", "baseline_beside"]


class DeterministicEstimator(nn.Module):
    """mu_hat = f(state, forces), a point estimate without uncertainty."""

    def __init__(self, normalizer: Normalizer, hidden: Sequence[int] = (20, 100),
                 activation: str = "tanh") -> None:
        super().__init__()
        self.normalizer = normalizer
        self.net = MLP(3 + normalizer.n_forces, hidden, 1, activation)

    def forward(self, inputs: Tensor, obs: Tensor) -> Tensor:
        return MU_LOC + MU_SCALE * self.net(self.normalizer.encoder_features(inputs, obs))[..., 0]


def fit_deterministic(est: DeterministicEstimator, data: TireData,
                      config: TrainConfig = TrainConfig()) -> dict:
    """Minimize the mean squared error to ground-truth mu (all rows with a label), with the
    same minibatches, Adam and early stopping on held-out runs as
    :func:`~rfe_pyro.inference.svi.fit`. Its own streams: the global one is set to
    ``config.seed`` (and left there: the estimator draws nothing from it)."""
    t0 = time.perf_counter()
    labelled = torch.nonzero(torch.isfinite(data.mu)).flatten()
    if len(labelled) == 0:
        raise ValueError("the deterministic baseline needs ground-truth mu")
    data = data.subset(labelled)
    train, val = data.split_runs(config.val_fraction, config.seed) if config.val_fraction else (
        data, None)
    torch.manual_seed(config.seed)
    opt = torch.optim.Adam(est.parameters(), lr=config.lr)
    batches = Minibatches(len(train), config.batch_size, config.seed)
    stopper = EarlyStopping(config.patience, min_delta=1e-6)
    hist: dict = {"val_steps": [], "val_mse": []}
    for step in tqdm(range(1, config.steps + 1), desc="L2 baseline",
                     disable=not config.progress, mininterval=0.5):
        idx = next(batches)
        loss = ((est(train.inputs[idx], train.obs[idx]) - train.mu[idx]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if val is not None and (step % config.val_every == 0 or step == config.steps):
            with torch.no_grad():
                v = float(((est(val.inputs, val.obs) - val.mu) ** 2).mean())
            hist["val_steps"].append(step)
            hist["val_mse"].append(v)
            if stopper.update(v, step, lambda: copy.deepcopy(est.state_dict())):
                break
    if stopper.best_state is not None:
        est.load_state_dict(stopper.best_state)
    hist["steps_run"], hist["best_step"] = step, stopper.best_step or step
    hist["seconds"] = time.perf_counter() - t0
    return hist


@contextmanager
def baseline_beside(est: DeterministicEstimator, data: TireData, config: TrainConfig,
                    beside: bool) -> Iterator[Callable[[], dict]]:
    """The L2 baseline's fit, started at once in a spawned process when ``beside`` (and
    ``est`` can be rebuilt there), so that it trains while this process fits the model.

    Yields ``finish()``: :func:`fit_deterministic`'s history, run here when not beside, or
    the worker's, waited for, with its weights loaded into ``est``. The same bytes either way
    (the baseline depends on its own seed alone, with this process's intra-op threads), and
    the global random stream is left where :func:`fit_deterministic` leaves it. An error or
    Ctrl-C leaving the block stops the worker (:func:`~rfe_pyro.processes.spawn_pool`)."""
    if not (beside and spawnable(est)):  # a normalizer from a notebook's __main__ stays here
        yield lambda: {**fit_deterministic(est, data, config), "beside": False}
        return
    quiet = dataclasses.replace(config, progress=False)  # one progress bar: the fit's
    with spawn_pool(1) as pool:  # an error or Ctrl-C leaving the block stops the worker
        # the rows as bytes, copied here: the fit reads them while the worker starts
        job = pool.submit(_fit_in_worker, to_bytes((est, data)), quiet,
                          torch.get_num_threads())

        def finish() -> dict:
            t0 = time.perf_counter()
            state, hist = job.result()
            est.load_state_dict(state)
            torch.manual_seed(config.seed)  # the stream as fit_deterministic here leaves it
            return {**hist, "beside": True, "waited": time.perf_counter() - t0}

        yield finish


def _fit_in_worker(sent: bytes, config: TrainConfig, threads: int) -> tuple[dict, dict]:
    """:func:`fit_deterministic` in a spawned process: the estimator and its rows arrive as
    bytes (:func:`~rfe_pyro.processes.to_bytes`)."""
    torch.set_num_threads(threads)
    est, data = from_bytes(sent)
    hist = fit_deterministic(est, data, config)
    return est.state_dict(), hist
