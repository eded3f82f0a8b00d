"""Decoders: (mu, tire state) -> location and scale of the observed forces.

A decoder is an ``nn.Module`` with ``forward(mu, inputs) -> (loc, scale)``: ``mu`` of shape
(..., N) (leading dims for particles, posterior draws or a friction grid), ``inputs`` the
physical states (N, 3) = [kappa, alpha, Fz]; ``loc`` and ``scale`` of shape
(..., N, n_forces) in N (and N m for Mz). Any module with that signature plugs in.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from rfe_pyro.data.schema import MU_LOC, MU_SCALE
from rfe_pyro.nets import MLP, Normalizer
from rfe_pyro.physics.brush import brush_forces
from rfe_pyro.physics.magic_formula import magic_formula
from rfe_pyro.physics.tir import MF61_COEFFICIENTS, TireParams

__all__ = ["MLPDecoder", "MagicFormulaDecoder", "HybridDecoder", "BrushDecoder"]

_MU_LOC, _MU_SCALE = MU_LOC, MU_SCALE  # friction feature scaling
_OUT = {"Fx": "Fx", "Fy": "Fy", "Mz": "Mz"}


def _features(mu: Tensor, inputs: Tensor, norm: Normalizer) -> Tensor:
    s = norm.states(inputs).expand(*mu.shape, 3)
    return torch.cat([((mu - _MU_LOC) / _MU_SCALE).unsqueeze(-1), s], dim=-1)


def _mean_and_slip_spread(mean: Callable[[Tensor, Tensor], Tensor], mu: Tensor,
                          inputs: Tensor, log_rel: Tensor) -> tuple[Tensor, Tensor]:
    """The mean (..., N, k) and the variance that slip-sensor noise puts on the forces
    through the slope, from one call of ``mean``.

    A slip measured with relative noise (kappa_meas = kappa (1 + r eps)) moves the force by
    about dF/dkappa * r |kappa| (likewise alpha), so the spread grows with slip and with the
    tire's slope: largest in the linear range at moderate slip, small where the force
    saturates. Slopes by forward differences (one step per slip, 1e-3 relative)."""
    rel = torch.exp(log_rel)
    h = 1e-3 * (inputs[..., :2].abs() + 1e-4)
    shifted = []
    for j in (1, 0):
        step = torch.zeros_like(inputs)
        step[..., j] = h[..., j]
        shifted.append(inputs + step)
    # one call on the states stacked (alpha stepped, kappa stepped, as measured) costs half
    # of three calls (the Magic Formula is hundreds of small ops). The stacking order and a
    # view of the mean per use make autograd sum mu's gradient in the order that three
    # calls did, so that a run keeps its bytes (tested against the three calls)
    out = mean(torch.stack([mu, mu, mu], dim=-2), torch.stack([*shifted, inputs], dim=-3))
    base = out[..., 2, :, :]
    var = torch.zeros_like(base)
    for j in (0, 1):
        slope = (out[..., 1 - j, :, :] - out[..., 2, :, :]) / h[..., j].unsqueeze(-1)
        var = var + (slope * rel[j] * inputs[..., j].abs().unsqueeze(-1)) ** 2
    return base, var


def _slip_noise_param(slip_noise: float) -> nn.Parameter | None:
    """log of the relative slip noise (kappa, alpha), learnable; None when 0 (off)."""
    if slip_noise < 0:
        raise ValueError("slip_noise must be >= 0 (relative slip-sensor noise; 0 turns it off)")
    if slip_noise == 0:
        return None
    return nn.Parameter(torch.full((2,), math.log(slip_noise)))


class _PhysicalDecoder(nn.Module):
    """A physical mean (:meth:`mean`) with the scale ``sqrt(s0^2 + (r |loc|)^2 [+ slip
    spread])``: learnable s0 (N), r (relative) and, when set, the slip noise."""

    log_s0: nn.Parameter
    log_r: nn.Parameter
    log_slip_noise: nn.Parameter | None

    def mean(self, mu: Tensor, inputs: Tensor) -> Tensor:
        raise NotImplementedError

    def forward(self, mu: Tensor, inputs: Tensor) -> tuple[Tensor, Tensor]:
        if self.log_slip_noise is None:
            loc, spread = self.mean(mu, inputs), None
        else:
            loc, spread = _mean_and_slip_spread(self.mean, mu, inputs, self.log_slip_noise)
        var = torch.exp(2 * self.log_s0) + (torch.exp(self.log_r) * loc) ** 2
        if spread is not None:
            var = var + spread
        return loc, torch.sqrt(var)


class MLPDecoder(nn.Module):
    """The paper's tire model: an MLP (hidden 20, 100) giving a mean and a scale per force.

    It predicts the utilized friction F / Fz (standardized), so forces scale with load; the
    scale is ``Fz * std * softplus(.) + 1 N``.
    """

    def __init__(self, normalizer: Normalizer, hidden: Sequence[int] = (20, 100),
                 activation: str = "tanh") -> None:
        super().__init__()
        self.normalizer = normalizer
        self.net = MLP(4, hidden, 2 * normalizer.n_forces, activation)

    def forward(self, mu: Tensor, inputs: Tensor) -> tuple[Tensor, Tensor]:
        out = self.net(_features(mu, inputs, self.normalizer))
        z_loc, z_scale = out.chunk(2, dim=-1)
        norm = self.normalizer
        loc = norm.forces_back(inputs, z_loc)
        scale = inputs[..., 2:3] * norm.f_std * F.softplus(z_scale) + 1.0
        return loc, scale


class MagicFormulaDecoder(_PhysicalDecoder):
    """Magic Formula 6.1 with learnable coefficients (initialized from a .tir file).

    The latent friction enters as LMUX = LMUY = mu (clamped to >= 0.02). The scale per force
    is ``sqrt(s0^2 + (r |loc|)^2)`` with learnable s0 (N) and r (relative), which covers the
    100 N force noise and, roughly, the force spread caused by slip noise. With
    ``slip_noise`` > 0 (the slip sensors' relative noise, learnable from that start) the
    spread that slip noise causes through the tire's slope is added to the variance.
    """

    def __init__(self, tire: TireParams, observe: Sequence[str] = ("Fx", "Fy"),
                 learn: Sequence[str] | None = None, slip_noise: float = 0.0) -> None:
        super().__init__()
        self.log_slip_noise = _slip_noise_param(slip_noise)
        self.tire = tire
        self.observe = tuple(observe)
        names = tuple(learn) if learn is not None else MF61_COEFFICIENTS
        unknown = [n for n in names if n not in tire]
        if unknown:
            raise KeyError(f"cannot learn unknown Magic Formula coefficients {unknown}")
        self.names = names
        self.coef = nn.ParameterDict(
            {n: nn.Parameter(torch.tensor(float(tire[n]))) for n in names})
        k = len(self.observe)
        self.log_s0 = nn.Parameter(torch.full((k,), float(torch.log(torch.tensor(150.0)))))
        self.log_r = nn.Parameter(torch.full((k,), float(torch.log(torch.tensor(0.05)))))

    def mean(self, mu: Tensor, inputs: Tensor) -> Tensor:
        m = mu.clamp(min=0.02)
        o = magic_formula(self.tire, inputs[..., 2], inputs[..., 0], inputs[..., 1],
                          LMUX=m, LMUY=m, coefficients=dict(self.coef.items()),
                          dtype=inputs.dtype, moment="Mz" in self.observe)
        return torch.stack([getattr(o, _OUT[f]) for f in self.observe], dim=-1)


class HybridDecoder(nn.Module):
    """Magic Formula mean plus an MLP residual (in units of Fz) and an MLP scale; with
    ``slip_noise`` > 0 the slip-noise spread through the Magic Formula's slope is added to
    the variance (see :class:`MagicFormulaDecoder`)."""

    def __init__(self, tire: TireParams, normalizer: Normalizer,
                 observe: Sequence[str] = ("Fx", "Fy"), hidden: Sequence[int] = (20, 100),
                 activation: str = "tanh", learn: Sequence[str] | None = (),
                 slip_noise: float = 0.0) -> None:
        super().__init__()
        self.physics = MagicFormulaDecoder(tire, observe, learn=learn)
        self.log_slip_noise = _slip_noise_param(slip_noise)
        self.normalizer = normalizer
        self.net = MLP(4, hidden, 2 * len(tuple(observe)), activation)
        nn.init.zeros_(self.net[-1].weight)  # start as the pure Magic Formula
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, mu: Tensor, inputs: Tensor) -> tuple[Tensor, Tensor]:
        out = self.net(_features(mu, inputs, self.normalizer))
        res, z_scale = out.chunk(2, dim=-1)
        fz = inputs[..., 2:3]
        if self.log_slip_noise is None:
            physical, spread = self.physics.mean(mu, inputs), None
        else:
            physical, spread = _mean_and_slip_spread(self.physics.mean, mu, inputs,
                                                     self.log_slip_noise)
        loc = physical + fz * self.normalizer.f_std * res
        scale = fz * self.normalizer.f_std * F.softplus(z_scale - 2.0) + 1.0
        if spread is not None:
            scale = torch.sqrt(scale**2 + spread)
        return loc, scale


class BrushDecoder(_PhysicalDecoder):
    """The combined-slip brush model with learnable friction scale and stiffnesses.

    Mean force = brush(Fz, kappa, alpha; friction = c_mu * mu, cx, cy), with c_mu, cx and cy
    learnable (positive, through logs; started at ``c_mu``, ``cx``, ``cy``); Mz is not
    modelled, so observe Fx,Fy. The scale per force is ``sqrt(s0^2 + (r |loc|)^2)`` with
    learnable s0 (N) and r (relative), plus the slip-noise spread with ``slip_noise`` > 0,
    as in :class:`MagicFormulaDecoder`.
    """

    def __init__(self, observe: Sequence[str] = ("Fx", "Fy"), c_mu: float = 1.15,
                 cx: float = 20.0, cy: float = 12.0, slip_noise: float = 0.0) -> None:
        super().__init__()
        self.log_slip_noise = _slip_noise_param(slip_noise)
        self.observe = tuple(observe)
        if self.observe != ("Fx", "Fy"):
            raise ValueError("the brush decoder models Fx and Fy only: observe Fx,Fy")
        if min(c_mu, cx, cy) <= 0:
            raise ValueError("brush decoder c_mu, cx and cy must be > 0")
        self.log_c_mu = nn.Parameter(torch.tensor(math.log(c_mu)))
        self.log_cx = nn.Parameter(torch.tensor(math.log(cx)))
        self.log_cy = nn.Parameter(torch.tensor(math.log(cy)))
        self.log_s0 = nn.Parameter(torch.full((2,), math.log(150.0)))
        self.log_r = nn.Parameter(torch.full((2,), math.log(0.05)))

    def mean(self, mu: Tensor, inputs: Tensor) -> Tensor:
        friction = torch.exp(self.log_c_mu) * mu.clamp(min=0.02)
        o = brush_forces(inputs[..., 2], inputs[..., 0], inputs[..., 1], friction,
                         torch.exp(self.log_cx), torch.exp(self.log_cy))
        return torch.stack([o.Fx, o.Fy], dim=-1)
