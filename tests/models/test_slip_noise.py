"""Slip-sensor noise through the tire's slope: the decoders' added spread matches a Monte
Carlo of the simulator's multiplicative slip noise and grows with slip in the linear range;
without slip noise the scale is the constant-plus-relative one."""

from __future__ import annotations

import pytest
import torch

from models.decoders import BrushDecoder, MagicFormulaDecoder


def _mc_sd(decoder, mu, inputs, rel=0.1, draws=20000) -> torch.Tensor:
    g = torch.Generator().manual_seed(1)
    eps = torch.randn(draws, *inputs.shape[:-1], 2, generator=g)
    noisy = inputs.expand(draws, *inputs.shape).clone()
    noisy[..., :2] = inputs[..., :2] * (1 + rel * eps)  # true slips around the measured ones
    with torch.no_grad():
        return decoder.mean(mu.expand(draws, -1), noisy).std(0)


@pytest.mark.parametrize("make", [lambda tire: MagicFormulaDecoder(tire, slip_noise=0.1),
                                  lambda tire: BrushDecoder(slip_noise=0.1)])
def test_slip_spread_matches_a_monte_carlo_of_the_slip_noise(tire, make) -> None:
    dec = make(tire)
    # pure longitudinal / lateral slips: the linear range, the peak region, saturation
    inputs = torch.tensor([[0.005, 0.0, 4000.0], [0.02, 0.0, 4000.0], [0.3, 0.0, 4000.0],
                           [0.0, 0.01, 4000.0], [0.0, 0.2, 4000.0]])
    mu = torch.full((5,), 0.8)
    with torch.no_grad():
        s0 = torch.sqrt(torch.exp(2 * dec.log_s0) + (torch.exp(dec.log_r)
                                                     * dec.mean(mu, inputs)) ** 2)
        spread = (dec(mu, inputs)[1] ** 2 - s0**2).clamp(min=0).sqrt()
    mc = _mc_sd(dec, mu, inputs)
    # the active force of each row: Fx for the kappa rows, Fy for the alpha rows
    active = torch.tensor([0, 0, 0, 1, 1])
    got, want = spread[torch.arange(5), active], mc[torch.arange(5), active]
    # first-order propagation holds off the brush model's saturation kink (the last row)
    rows = [0, 1, 2, 3]
    assert torch.allclose(got[rows], want[rows], rtol=0.05, atol=1.0)
    assert float(got[1]) > 2 * float(got[0]) > 50.0  # grows with slip in the linear range


def test_slip_noise_off_leaves_the_scale_as_before(tire) -> None:
    on, off = MagicFormulaDecoder(tire, slip_noise=0.1), MagicFormulaDecoder(tire)
    inputs = torch.tensor([[0.01, 0.02, 4000.0]])
    mu = torch.tensor([0.7])
    with torch.no_grad():
        assert torch.equal(on(mu, inputs)[0], off(mu, inputs)[0])
        assert float(on(mu, inputs)[1].min()) > float(off(mu, inputs)[1].min())
    with pytest.raises(ValueError, match="slip_noise must be >= 0"):
        MagicFormulaDecoder(tire, slip_noise=-0.1)


@pytest.mark.parametrize("decoder", ["mf", "hybrid", "brush"])
def test_slip_noise_trains_its_own_level(tire, decoder) -> None:
    from guides import GuideSpec, build_guide
    from models import ModelSpec, build_model
    from rfe_pyro.inference.batches import joint_parameters, label_rows
    from rfe_pyro.inference.losses import make_elbo
    from rfe_pyro.nets import Normalizer
    from tests.helpers import synthetic

    data = synthetic(128)
    norm = Normalizer(2).fit(data.inputs, data.obs)
    model = build_model(ModelSpec(decoder=decoder, decoder_args={"slip_noise": 0.1}), norm,
                        tire)
    guide = build_guide(GuideSpec(), norm, model.prior, model.label_sigma)
    loss = make_elbo("meanfield").differentiable_loss(
        model, guide, data.inputs, data.obs, mu_label=label_rows(data.mu, 0.5, seed=0))
    loss.backward()
    grad = model.decoder.log_slip_noise.grad
    assert grad is not None and torch.isfinite(grad).all() and float(grad.abs().sum()) > 0
    assert all(torch.isfinite(p.grad).all() for p in joint_parameters(model, guide)
               if p.grad is not None)


def _three_calls(decoder, mu: torch.Tensor, inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The hybrid decoder's (loc, scale) with the slip spread from three calls of the Magic
    Formula (as computed before the one stacked call), its reference."""
    import torch.nn.functional as F

    from models.decoders import _features

    out = decoder.net(_features(mu, inputs, decoder.normalizer))
    res, z_scale = out.chunk(2, dim=-1)
    fz, f_std = inputs[..., 2:3], decoder.normalizer.f_std
    physical = decoder.physics.mean(mu, inputs)
    loc = physical + fz * f_std * res
    scale = fz * f_std * F.softplus(z_scale - 2.0) + 1.0
    rel, var = torch.exp(decoder.log_slip_noise), torch.zeros_like(physical)
    for j in (0, 1):
        x = inputs[..., j]
        h = 1e-3 * (x.abs() + 1e-4)
        step = torch.zeros_like(inputs)
        step[..., j] = h
        slope = (decoder.physics.mean(mu, inputs + step) - physical) / h.unsqueeze(-1)
        var = var + (slope * rel[j] * x.abs().unsqueeze(-1)) ** 2
    return loc, torch.sqrt(scale**2 + var)


def _stacked_and_three_calls(tire, shape):
    from models.decoders import HybridDecoder
    from rfe_pyro.nets import Normalizer

    g = torch.Generator().manual_seed(3)
    n = shape[-1]
    inputs = torch.stack([0.05 * torch.randn(n, generator=g), 0.05 * torch.randn(n, generator=g),
                          3000 + 2000 * torch.rand(n, generator=g)], dim=-1)
    obs = 2000 * torch.randn(n, 2, generator=g)
    dec = HybridDecoder(tire, Normalizer(2).fit(inputs, obs), slip_noise=0.1)
    torch.nn.init.normal_(dec.net[-1].weight, std=0.1, generator=g)  # a residual, not zeros
    got = []
    for forward in (dec, lambda m, x: _three_calls(dec, m, x)):
        dec.zero_grad()
        src = torch.linspace(0.0, 1.0, n).expand(shape).clone().requires_grad_(True)
        loc, scale = forward(0.1 + src, inputs)
        torch.distributions.Normal(loc, scale).log_prob(obs).sum().backward()
        got.append([loc, scale, src.grad] + [p.grad.clone() for p in dec.parameters()
                                              if p.grad is not None])
    assert len(got[0]) == len(got[1]) > 3
    return got


@pytest.mark.parametrize("shape", [(1500,), (4, 1500)])
def test_one_stacked_call_gives_the_three_calls_bytes(tire, shape) -> None:
    """The default decoder's forces, scales and every gradient (mu's included, whose sum of
    three parts depends on autograd's order) equal three separate calls' bit for bit, so
    that runs trained before the stacked call keep their bytes."""
    stacked, three = _stacked_and_three_calls(tire, shape)
    assert all(torch.equal(a, b) for a, b in zip(stacked, three, strict=True))

