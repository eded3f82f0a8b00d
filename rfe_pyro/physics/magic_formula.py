"""Magic Formula 6.1 steady-state tire forces with combined slip, in torch.

Equations of Pacejka, *Tire and Vehicle Dynamics*, 3rd ed. (2012), ch. 4 (4.E1-4.E78), in
the conventions of MFeval's ``useMode = 111``: ISO-W axes, combined slip, no alpha-star
(alpha* = alpha, gamma* = gamma), no turn slip, limit checks on (kappa, alpha, gamma, Fz and
pressure clipped to the file's ranges, Ex/Exa/Eyk clipped to <= 1), the low-speed
reductions below VXLOW, Amu = 1 and LMUV = 0 (so LMUX* = LMUX' = LMUX), epsilon = 1e-6 with
sign protection. The aligning moment follows MFeval: Bt/Dt/alpha_eq from Besselink et al.
(2010) eqs. A54-A60 and Fy' from Fy0 at zero camber times the cambered Gyk.

One function serves the simulator (float64), validation against MFeval (float64), a
learnable physics decoder (float32, coefficients passed as tensors that require grad) and
the oracle posterior (LMUX/LMUY as tensors over a friction grid). Everything broadcasts.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import NamedTuple

import torch
from torch import Tensor

from rfe_pyro.physics.tir import TireParams

__all__ = ["MFOutput", "magic_formula", "EPS"]

EPS = 1e-6  # Pacejka's epsilon (4.E6a), MFeval's value for every protected denominator

Scalar = float | Tensor


class MFOutput(NamedTuple):
    """Forces (N), aligning moment (N m), friction coefficients and slip stiffnesses."""

    Fx: Tensor
    Fy: Tensor
    Mz: Tensor | None  # None from magic_formula(..., moment=False)
    mux: Tensor
    muy: Tensor
    Kxk: Tensor  # longitudinal slip stiffness dFx0/dkappa at kappa = 0, N
    Kya: Tensor  # cornering stiffness dFy0/dalpha at alpha = 0, N/rad


def _sgn(x: Tensor) -> Tensor:
    # sign with sign(0) = +1, so that an epsilon never cancels (MFeval's protection)
    return torch.ones_like(x).masked_fill_(x < 0, -1.0)  # not where(): one op fewer, no cast


def _cos_atan(x: Tensor) -> Tensor:
    return torch.rsqrt(1.0 + x * x)  # cos(atan(x)), exactly, cheaper


def _mf_curve(B: Scalar, C: Scalar, D: Scalar, E: Scalar, x: Tensor) -> Tensor:
    bx = B * x
    return D * torch.sin(C * torch.atan(bx - E * (bx - torch.atan(bx))))


def _weight(B: Tensor, C: Scalar, E: Scalar, x: Tensor) -> Tensor:
    bx = B * x
    return torch.cos(C * torch.atan(bx - E * (bx - torch.atan(bx))))


def _as_tensor(x: Scalar | None, dtype: torch.dtype, device: torch.device | None) -> Tensor:
    return torch.as_tensor(0.0 if x is None else x, dtype=dtype, device=device)


def _infer_dtype(*xs: object) -> torch.dtype:
    for x in xs:
        if isinstance(x, Tensor) and x.is_floating_point():
            return x.dtype
    return torch.get_default_dtype()


def magic_formula(
    tire: TireParams,
    Fz: Scalar,
    kappa: Scalar,
    alpha: Scalar,
    gamma: Scalar = 0.0,
    Vx: Scalar | None = None,
    LMUX: Scalar | None = None,
    LMUY: Scalar | None = None,
    *,
    pressure: Scalar | None = None,
    coefficients: Mapping[str, Scalar] | None = None,
    dtype: torch.dtype | None = None,
    moment: bool = True,
) -> MFOutput:
    """Evaluate MF 6.1 combined-slip forces and aligning moment.

    Args:
        tire: parameters from :func:`rfe_pyro.tir.read_tir`.
        Fz: normal load, N (>= 0; clipped to [0, FZMAX]).
        kappa: longitudinal slip ratio (clipped to [KPUMIN, KPUMAX]).
        alpha: slip angle, rad, ISO-W (clipped to [ALPMIN, ALPMAX]).
        gamma: inclination (camber) angle, rad.
        Vx: forward speed of the wheel centre, m/s; default the file's LONGVL.
        LMUX, LMUY: peak-friction scaling; road friction enters here. Default the file's.
        pressure: inflation pressure, Pa; default INFLPRES.
        coefficients: overrides for any numeric key (e.g. ``{"PDX1": tensor}`` to learn it).
        dtype: computation dtype; default that of the first floating tensor input.
        moment: compute the aligning moment; False leaves ``Mz`` None, for callers that
            need the forces only (a decoder observing Fx and Fy, the oracle): the forces
            are the same bytes (Mz is computed after them from them, never into them) at
            about two thirds of the cost where friction varies, the moment taking more
            transcendental calls than both forces.

    Returns:
        :class:`MFOutput` of tensors broadcast to the inputs' common shape.
    """
    P = dict(tire.values)
    if coefficients:
        unknown = [k for k in coefficients if k not in P]
        if unknown:
            raise KeyError(f"unknown Magic Formula coefficients: {unknown}")
        P.update(coefficients)
    if LMUX is not None:
        P["LMUX"] = LMUX
    if LMUY is not None:
        P["LMUY"] = LMUY
    dtype = dtype or _infer_dtype(Fz, kappa, alpha, gamma, Vx, LMUX, LMUY)
    dev = next((x.device for x in (Fz, kappa, alpha) if isinstance(x, Tensor)), None)
    Fz_in = _as_tensor(Fz, dtype, dev)
    kappa = _as_tensor(kappa, dtype, dev)
    alpha = _as_tensor(alpha, dtype, dev)
    gamma = _as_tensor(gamma, dtype, dev)
    Vx = _as_tensor(P["LONGVL"] if Vx is None else Vx, dtype, dev)
    press = P["INFLPRES"] if pressure is None else pressure
    if isinstance(press, Tensor):
        press = press.to(dtype).clamp(P["PRESMIN"], P["PRESMAX"])
    else:
        press = min(max(float(press), P["PRESMIN"]), P["PRESMAX"])

    # --- limit checks and low-speed reductions (MFeval parseInputs) ---
    vxlow = P["VXLOW"]
    low = Vx.abs() <= vxlow
    lin_red = torch.where(low, (Vx / vxlow).abs(), 1.0)
    smooth = torch.where(low, 0.5 - 0.5 * torch.cos(math.pi * Vx / vxlow), 1.0)
    kappa = kappa * lin_red
    speed_sum = Vx.abs() + (torch.tan(alpha) * Vx).abs()
    alpha = torch.where(speed_sum < vxlow, alpha * speed_sum / vxlow, alpha)
    alpha = alpha.clamp(P["ALPMIN"], P["ALPMAX"])
    gamma = gamma.clamp(P["CAMMIN"], P["CAMMAX"])
    kappa = kappa.clamp(P["KPUMIN"], P["KPUMAX"])
    Fz = Fz_in.clamp(0.0, P["FZMAX"])
    sgn_vx = _sgn(Vx)

    # --- basic quantities (4.E1-4.E8) ---
    Fz0p = P["LFZO"] * P["FNOMIN"]
    dfz = (Fz - Fz0p) / Fz0p
    dpi = (press - P["NOMPRES"]) / P["NOMPRES"]
    LMUXs, LMUYs = P["LMUX"], P["LMUY"]  # LMUV = 0, Amu = 1: starred = primed = LMU*
    g2 = gamma * gamma
    fz_pos = Fz > 0

    # --- pure longitudinal slip (4.E9-4.E18) ---
    Cx = P["PCX1"] * P["LCX"]
    mux = (P["PDX1"] + P["PDX2"] * dfz) * (1 + P["PPX3"] * dpi + P["PPX4"] * dpi**2)
    mux = torch.where(fz_pos, mux * (1 - P["PDX3"] * g2) * LMUXs, 0.0)
    Dx = mux * Fz
    Kxk = (Fz * (P["PKX1"] + P["PKX2"] * dfz) * torch.exp(P["PKX3"] * dfz)
           * (1 + P["PPX1"] * dpi + P["PPX2"] * dpi**2) * P["LKX"])
    Bx = Kxk / (Cx * Dx + EPS * _sgn(Dx))
    SHx = (P["PHX1"] + P["PHX2"] * dfz) * P["LHX"] * smooth
    SVx = Fz * (P["PVX1"] + P["PVX2"] * dfz) * P["LVX"] * LMUXs * smooth
    kx = kappa + SHx
    Ex = ((P["PEX1"] + P["PEX2"] * dfz + P["PEX3"] * dfz**2)
          * (1 - P["PEX4"] * _sgn(kx)) * P["LEX"]).clamp(max=1.0)
    Fx0 = (_mf_curve(Bx, Cx, Dx, Ex, kx) + SVx) * sgn_vx

    # --- pure lateral slip (4.E19-4.E30), with camber and at zero camber (for Mz) ---
    Cy = P["PCY1"] * P["LCY"]
    fz_n = Fz / Fz0p
    press_ky = 1 + P["PPY1"] * dpi
    press_k2 = 1 + P["PPY2"] * dpi
    Kya = (P["PKY1"] * Fz0p * press_ky * (1 - P["PKY3"] * gamma.abs())
           * torch.sin(P["PKY4"] * torch.atan(fz_n / ((P["PKY2"] + P["PKY5"] * g2) * press_k2)))
           * P["LKY"])
    Kyap = Kya + EPS * _sgn(Kya)
    SVyg = Fz * (P["PVY3"] + P["PVY4"] * dfz) * gamma * P["LKYC"] * LMUYs
    Kyg0 = Fz * (P["PKY6"] + P["PKY7"] * dfz) * (1 + P["PPY5"] * dpi) * P["LKYC"]
    SHy0 = (P["PHY1"] + P["PHY2"] * dfz) * P["LHY"]
    SHy = (SHy0 + (Kyg0 * gamma - SVyg) / Kyap) * smooth
    SVy0 = Fz * (P["PVY1"] + P["PVY2"] * dfz) * P["LVY"] * LMUYs
    SVy = (SVy0 + SVyg) * smooth
    muy_g0 = (P["PDY1"] + P["PDY2"] * dfz) * (1 + P["PPY3"] * dpi + P["PPY4"] * dpi**2) * LMUYs
    muy_g0 = torch.where(fz_pos, muy_g0, 0.0)
    muy = muy_g0 * (1 - P["PDY3"] * g2)
    Dy = muy * Fz
    ay = alpha + SHy
    Ey = ((P["PEY1"] + P["PEY2"] * dfz)
          * (1 + P["PEY5"] * g2 - (P["PEY3"] + P["PEY4"] * gamma) * _sgn(ay))
          * P["LEY"]).clamp(max=1.0)
    By = Kya / (Cy * Dy + EPS * _sgn(Dy))
    Fy0 = _mf_curve(By, Cy, Dy, Ey, ay) + SVy

    # --- combined slip (4.E50-4.E67) ---
    Exa = (P["REX1"] + P["REX2"] * dfz).clamp(max=1.0)
    SHxa = P["RHX1"]
    Bxa = (P["RBX1"] + P["RBX3"] * g2) * _cos_atan(P["RBX2"] * kappa) * P["LXAL"]
    Gxa = _weight(Bxa, P["RCX1"], Exa, alpha + SHxa) / _weight(Bxa, P["RCX1"], Exa, SHxa)
    Fx = Gxa * Fx0

    SHyk = P["RHY1"] + P["RHY2"] * dfz
    Eyk = (P["REY1"] + P["REY2"] * dfz).clamp(max=1.0)
    cos_by = _cos_atan(P["RBY2"] * (alpha - P["RBY3"]))
    Byk = (P["RBY1"] + P["RBY4"] * g2) * cos_by * P["LYKA"]
    Gyk = _weight(Byk, P["RCY1"], Eyk, kappa + SHyk) / _weight(Byk, P["RCY1"], Eyk, SHyk)
    DVyk = muy * Fz * (P["RVY1"] + P["RVY2"] * dfz + P["RVY3"] * gamma) * _cos_atan(
        P["RVY4"] * alpha)
    SVyk = DVyk * torch.sin(P["RVY5"] * torch.atan(P["RVY6"] * kappa)) * P["LVYKA"] * smooth
    Fy = Gyk * Fy0 + SVyk

    if not moment:  # everything below feeds Mz alone
        Fx, Fy, mux, muy, Kxk, Kya = torch.broadcast_tensors(Fx, Fy, mux, muy, Kxk, Kya)
        return MFOutput(Fx, Fy, None, mux, muy, Kxk, Kya)

    # zero-camber twin, needed for Fy' in the aligning moment (4.E74)
    Kya0 = P["PKY1"] * Fz0p * press_ky * torch.sin(
        P["PKY4"] * torch.atan(fz_n / (P["PKY2"] * press_k2))) * P["LKY"]
    SHy_g0 = SHy0 * smooth
    ay_g0 = alpha + SHy_g0
    Dy_g0 = muy_g0 * Fz
    Ey_g0 = ((P["PEY1"] + P["PEY2"] * dfz) * (1 - P["PEY3"] * _sgn(ay_g0))
             * P["LEY"]).clamp(max=1.0)
    By_g0 = Kya0 / (Cy * Dy_g0 + EPS * _sgn(Dy_g0))
    Fy0_g0 = _mf_curve(By_g0, Cy, Dy_g0, Ey_g0, ay_g0) + SVy0 * smooth

    # --- aligning moment (4.E31-4.E49, 4.E71-4.E78; Besselink A54-A60) ---
    vsy = torch.tan(alpha) * Vx.abs()
    vc = torch.sqrt(Vx * Vx + vsy * vsy)
    cos_alpha_p = Vx / (vc + EPS)  # cos(alpha'), alpha' = acos(Vcx / Vc') (4.E6)
    alpha_r = alpha + SHy + SVy / Kyap
    alpha_t = alpha + P["QHZ1"] + P["QHZ2"] * dfz + (P["QHZ3"] + P["QHZ4"] * dfz) * gamma
    Bt = ((P["QBZ1"] + P["QBZ2"] * dfz + P["QBZ3"] * dfz**2)
          * (1 + P["QBZ4"] * gamma + P["QBZ5"] * gamma.abs()) * P["LKY"] / LMUYs)
    Ct = P["QCZ1"]
    R0 = P["UNLOADED_RADIUS"]
    Dt = ((P["QDZ1"] + P["QDZ2"] * dfz) * (1 - P["PPZ1"] * dpi)
          * (1 + P["QDZ3"] * gamma + P["QDZ4"] * g2) * Fz * (R0 / Fz0p) * P["LTR"])
    Et = ((P["QEZ1"] + P["QEZ2"] * dfz + P["QEZ3"] * dfz**2)
          * (1 + (P["QEZ4"] + P["QEZ5"] * gamma) * (2 / math.pi) * torch.atan(Bt * Ct * alpha_t))
          ).clamp(max=1.0)
    Br = P["QBZ9"] * P["LKY"] / LMUYs + P["QBZ10"] * By * Cy
    Dr = (Fz * R0 * ((P["QDZ6"] + P["QDZ7"] * dfz) * P["LRES"]
                     + ((P["QDZ8"] + P["QDZ9"] * dfz) * (1 + P["PPZ2"] * dpi)
                        + (P["QDZ10"] + P["QDZ11"] * dfz) * gamma.abs()) * gamma * P["LKZC"])
          * LMUYs * sgn_vx * torch.cos(alpha))
    k_ratio2 = (Kxk / Kyap * kappa) ** 2
    # sqrt kept away from 0 so that gradients stay finite at alpha_r = kappa = 0
    ar_eq = torch.atan(torch.sqrt((torch.tan(alpha_r) ** 2 + k_ratio2).clamp(min=1e-30)))
    at_eq = torch.atan(torch.sqrt((torch.tan(alpha_t) ** 2 + k_ratio2).clamp(min=1e-30)))
    ar_eq = ar_eq * _sgn(alpha_r)
    at_eq = at_eq * _sgn(alpha_t)
    s = R0 * (P["SSZ1"] + P["SSZ2"] * (Fy / P["FNOMIN"]) + (P["SSZ3"] + P["SSZ4"] * dfz) * gamma)
    s = s * P["LS"]
    Mzr = Dr * _cos_atan(Br * ar_eq) * smooth  # Cr = 1
    t = (_weight(Bt, Ct, Et, at_eq) * Dt * cos_alpha_p) * P["LFZO"] * smooth
    # Fy' = Gyk * Fy0(gamma = 0) (4.E74); MFeval keeps the camber in Gyk
    Mz = -t * (Gyk * Fy0_g0) + Mzr + s * Fx
    # views of the common shape (torch.broadcast_tensors: torch.broadcast_shapes goes
    # through its Python reference and cost 9 % of a simulation, one call per time step)
    return MFOutput(*torch.broadcast_tensors(Fx, Fy, Mz, mux, muy, Kxk, Kya))
