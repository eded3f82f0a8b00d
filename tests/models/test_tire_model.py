"""Every prior x likelihood x decoder x guide runs an SVI step; ELBOs agree; plate scaling."""

from __future__ import annotations

import itertools

import pyro
import pyro.poutine as poutine
import pytest
import torch

from guides import GuideSpec, build_guide
from models import LabelSigma, ModelSpec, NormalPrior, build_model
from rfe_pyro.inference.batches import joint_parameters, label_rows
from rfe_pyro.inference.losses import make_elbo
from rfe_pyro.nets import Normalizer
from tests.helpers import synthetic

GUIDE_FOR = {"normal": ("amortized", "mixture", "flow", "per-row"), "truncnormal": ("bounded",),
             "beta": ("bounded",)}
COMBOS = [(p, lik, dec, g) for p, lik, dec in itertools.product(
    ("normal", "truncnormal", "beta"), ("gaussian", "studentt"), ("mlp", "mf", "hybrid",
                                                                  "brush"))
    for g in GUIDE_FOR[p]]
# the learned prior p(mu | state) with every guide (its kernel varies per row)
COMBOS += [("state", "gaussian", dec, g) for dec in ("mlp", "hybrid")
           for g in ("amortized", "mixture", "flow", "per-row")]


def _build(tire, prior="normal", likelihood="gaussian", decoder="mlp", guide="amortized",
           observe=("Fx", "Fy"), n=256):
    data = synthetic(n, observe=observe)
    norm = Normalizer(len(observe)).fit(data.inputs, data.obs)
    model = build_model(ModelSpec(prior=prior, likelihood=likelihood, decoder=decoder,
                                  observe=observe), norm, tire)
    # the Beta prior has no Gaussian kernel for the closed-form label update
    g = build_guide(GuideSpec(guide=guide, label_update=prior != "beta"), norm, model.prior,
                    model.label_sigma, num_rows=len(data))
    return data, model, g


@pytest.mark.parametrize(("prior", "likelihood", "decoder", "guide"), COMBOS)
@pytest.mark.parametrize("elbo", ["trace", "meanfield"])
def test_one_svi_step_every_combination(tire, prior, likelihood, decoder, guide, elbo) -> None:
    data, model, g = _build(tire, prior, likelihood, decoder, guide)
    params = joint_parameters(model, g)
    before = [p.detach().clone() for p in params]
    opt = torch.optim.Adam(params, lr=1e-3)
    labels = label_rows(data.mu, 0.5, seed=0)
    idx = torch.arange(64)
    loss = make_elbo(elbo).differentiable_loss(
        model, g, data.inputs[idx], data.obs[idx], mu_label=labels[idx], index=idx,
        num_data=len(data))
    assert torch.isfinite(loss)
    opt.zero_grad()
    loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in params if p.grad is not None)
    opt.step()
    assert any(not torch.equal(a, p) for a, p in zip(before, params, strict=True))
    assert len(pyro.get_param_store()) == 0  # nothing leaks into the global param store


def test_observe_mz(tire) -> None:
    data, model, g = _build(tire, decoder="mf", observe=("Fx", "Fy", "Mz"))
    loss = make_elbo("trace").differentiable_loss(model, g, data.inputs, data.obs)
    assert torch.isfinite(loss)


def test_trace_and_meanfield_elbo_agree_in_expectation(tire) -> None:
    data, model, g = _build(tire, n=64)
    labels = label_rows(data.mu, 0.5, seed=1)
    args = (model, g, data.inputs, data.obs)
    with torch.no_grad():
        a = make_elbo("trace", 4000).loss(*args, mu_label=labels)
        b = make_elbo("meanfield", 4000).loss(*args, mu_label=labels)
        # Monte Carlo spread of the single-particle estimate, for the tolerance
        singles = torch.tensor([make_elbo("trace").loss(*args, mu_label=labels)
                                for _ in range(200)])
    se = float(singles.std()) / 4000**0.5
    assert abs(a - b) < 5 * se + 1e-3 * abs(b)


def test_minibatch_scaling_by_the_plate(tire) -> None:
    data, model, g = _build(tire, n=128)
    idx = torch.arange(16)
    tr = poutine.trace(model).get_trace(data.inputs[idx], data.obs[idx], index=idx,
                                        num_data=len(data))
    assert tr.nodes["F"]["scale"] == pytest.approx(128 / 16)
    assert tr.nodes["mu"]["value"].shape == (16,)


def test_model_samples_forces_without_obs(tire) -> None:
    data, model, _ = _build(tire)
    tr = poutine.trace(model).get_trace(data.inputs)
    assert tr.nodes["F"]["value"].shape == data.obs.shape


def test_bad_specs_are_refused(tire) -> None:
    with pytest.raises(ValueError,
                       match="unknown prior 'laplace'; registered: beta, mixture, normal"):
        ModelSpec(prior="laplace")
    with pytest.raises(ValueError, match="has no argument.*hihg.*it takes loc, scale, low, high"):
        ModelSpec(prior="truncnormal", prior_args={"hihg": 1.2})
    # a value of another kind than its default's, named before the part is built (a word
    # for a number had been a TypeError from inside the prior, 3.5 mixture components built)
    with pytest.raises(ValueError, match=r"prior 'state': min_scale must be a number \(its "
                                         r"default is 0.02\), got \"abc\""):
        ModelSpec(prior="state", prior_args={"min_scale": "abc"})
    with pytest.raises(ValueError, match="population_mix must be true or false .*got 1$"):
        ModelSpec(prior="state", prior_args={"population_mix": 1})
    with pytest.raises(ValueError, match="components must be a whole number .*got 3.5$"):
        GuideSpec("mixture", guide_args={"components": 3.5})
    with pytest.raises(ValueError, match="slip_noise must be a number .*got true$"):
        ModelSpec(decoder="hybrid", decoder_args={"slip_noise": True})
    ModelSpec(prior="truncnormal", prior_args={"low": 0, "high": 1})  # an int for a float
    with pytest.raises(ValueError, match="no Gaussian kernel"):
        build_guide(GuideSpec("bounded"), norm := Normalizer(2),
                    build_model(ModelSpec(prior="beta"), norm).prior, LabelSigma())
    with pytest.raises(ValueError, match="observe must be"):
        ModelSpec(observe=("Fy",))
    norm = Normalizer(2)
    with pytest.raises(ValueError, match="needs a tire"):
        build_model(ModelSpec(decoder="mf"), norm, None)
    bounded = build_model(ModelSpec(prior="truncnormal"), norm)
    with pytest.raises(ValueError, match="use guide 'bounded'"):
        build_guide(GuideSpec("amortized"), norm, bounded.prior)
    with pytest.raises(ValueError, match="needs a bounded prior"):
        build_guide(GuideSpec("bounded"), norm, NormalPrior())
    data, model, g = _build(tire)
    with pytest.raises(ValueError, match="obs must have shape"):
        model(data.inputs, data.obs[:, :1])
