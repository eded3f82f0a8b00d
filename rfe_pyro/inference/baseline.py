"""The deterministic baseline of the paper's Fig. 6: the encoder's architecture, one output,
trained by L2 on ground-truth friction of the same rows."""

from __future__ import annotations

import copy
from collections.abc import Sequence

import torch
from torch import Tensor, nn
from tqdm.auto import tqdm

from rfe_pyro.data.schema import MU_LOC, MU_SCALE
from rfe_pyro.data.tensors import TireData
from rfe_pyro.inference.batches import Minibatches
from rfe_pyro.inference.convergence import EarlyStopping
from rfe_pyro.inference.train_config import TrainConfig
from rfe_pyro.nets import MLP, Normalizer

__all__ = ["DeterministicEstimator", "fit_deterministic"]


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
    :func:`~rfe_pyro.inference.svi.fit`."""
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
    return hist
