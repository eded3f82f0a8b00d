"""A user-defined likelihood and decoder plug in without touching library code."""

from __future__ import annotations

import pyro.distributions as dist
import torch
from torch import nn

from guides import AmortizedNormalGuide
from models import NormalPrior, TireModel
from rfe_pyro.inference.predict import predict
from rfe_pyro.inference.svi import TrainConfig, fit
from rfe_pyro.nets import Normalizer
from tests.helpers import synthetic


class LaplaceLikelihood:
    """A user's family: Laplace errors."""

    def __call__(self, loc: torch.Tensor, scale: torch.Tensor) -> dist.Distribution:
        return dist.Laplace(loc, scale).to_event(1)


class LinearDecoder(nn.Module):
    """A user's decoder: force = mu * Fz * tanh(a * slip), constant scale."""

    def __init__(self) -> None:
        super().__init__()
        self.a = nn.Parameter(torch.tensor([10.0, -10.0]))
        self.log_s = nn.Parameter(torch.tensor([5.0, 5.0]))

    def forward(self, mu: torch.Tensor, inputs: torch.Tensor):
        slip = inputs[..., :2]
        loc = mu[..., None] * inputs[..., 2:3] * torch.tanh(self.a * slip)
        return loc, torch.exp(self.log_s).expand(loc.shape)


def test_user_likelihood_and_decoder_train_and_predict() -> None:
    data = synthetic(400)
    norm = Normalizer(2).fit(data.inputs, data.obs)
    model = TireModel(LinearDecoder(), LaplaceLikelihood(), NormalPrior(), norm)
    guide = AmortizedNormalGuide(norm)
    res = fit(model, guide, data, TrainConfig(steps=60, batch_size=128, val_every=20,
                                              progress=False))
    assert len(res.val_loss) >= 1 and all(torch.isfinite(torch.tensor(res.val_loss)))
    assert res.train_loss[-1] < res.train_loss[0]
    pred = predict(model, guide, data)
    assert pred.force_scale.shape == (400, 2) and (pred.force_scale > 0).all()
