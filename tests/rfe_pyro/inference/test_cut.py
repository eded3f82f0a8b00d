"""Cut feedback: unlabelled rows train the guide only; the model learns from labelled rows."""

from __future__ import annotations

import pyro
import pytest
import torch

from guides import GuideSpec, build_guide
from models import ModelSpec, build_model
from rfe_pyro.inference.svi import TrainConfig, _cut_step, _svi_loss, fit, make_elbo
from rfe_pyro.nets import Normalizer
from tests.helpers import synthetic


def _parts(data):
    norm = Normalizer(2).fit(data.inputs, data.obs)
    model = build_model(ModelSpec(), norm)
    guide = build_guide(GuideSpec(), norm, model.prior, model.label_sigma)
    return model, guide


def _grads(module) -> list[torch.Tensor | None]:
    return [None if p.grad is None else p.grad.clone() for p in module.parameters()]


def test_unlabelled_rows_move_the_guide_but_not_the_model() -> None:
    data = synthetic(512)
    model, guide = _parts(data)
    unlabelled = torch.full((len(data),), float("nan"))
    _cut_step(make_elbo("meanfield"), model, guide, data, unlabelled, torch.arange(256), 0.0)
    assert all(g is None for g in _grads(model))
    assert any(g is not None and g.abs().sum() > 0 for g in _grads(guide))


def test_the_model_gradient_is_the_labelled_objective_alone() -> None:
    data = synthetic(512)
    model, guide = _parts(data)
    mu_label = torch.where(torch.arange(len(data)) % 2 == 0, data.mu, float("nan"))
    idx = torch.arange(256)
    elbo = make_elbo("meanfield")
    pyro.set_rng_seed(3)
    _cut_step(elbo, model, guide, data, mu_label, idx, 1.0)
    cut = _grads(model)
    model.zero_grad(set_to_none=True)
    guide.zero_grad(set_to_none=True)
    # the same draws: the guide's term first (its draws), then the labelled rows' objective
    pyro.set_rng_seed(3)
    _svi_loss(elbo, model, guide, data, torch.full_like(mu_label, float("nan")), idx, 0.0)
    lab = idx[torch.isfinite(mu_label[idx])]
    (0.5 * _svi_loss(elbo, model, guide, data, mu_label, lab, 1.0)).backward()
    for a, b in zip(cut, _grads(model), strict=True):
        assert a is not None and torch.allclose(a, b, atol=1e-6)
    # without the cut the unlabelled rows reach the model: the gradients differ
    model.zero_grad(set_to_none=True)
    pyro.set_rng_seed(3)
    _svi_loss(elbo, model, guide, data, mu_label, idx, 1.0).backward()
    assert any(not torch.allclose(a, b, atol=1e-6) for a, b in zip(cut, _grads(model)))


def test_cut_needs_labelled_rows() -> None:
    with pytest.raises(ValueError, match="cut needs labelled rows"):
        TrainConfig(cut=True, labelled_fraction=0.0)


def test_a_cut_fit_learns_and_records_its_validation() -> None:
    data = synthetic(4000, runs=10)
    model, guide = _parts(data)
    before = [p.detach().clone() for p in model.parameters()]
    res = fit(model, guide, data, TrainConfig(steps=400, batch_size=256, lr=3e-3, val_every=100,
                                              progress=False, cut=True))
    assert res.val_loss0 is not None and min(res.val_loss) < res.val_loss0
    assert any(not torch.equal(a, p) for a, p in zip(before, model.parameters()))
