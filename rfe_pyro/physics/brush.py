"""Brush tire model with combined slip and friction as a parameter (Pacejka 2012, ch. 3).

The tread is a row of elastic bristles under a parabolic pressure distribution. With
theoretical slips sigma_x = kappa / (1 + kappa), sigma_y = tan(alpha) / (1 + kappa) and
the normalized slip psi = |(C_x sigma_x, C_y sigma_y)| / (3 mu Fz), the resultant force is

    F = mu Fz (3 psi - 3 psi^2 + psi^3)   for psi < 1   (adhesion and sliding zones)
    F = mu Fz                              otherwise     (full sliding)

directed along (C_x sigma_x, C_y sigma_y). At small slip Fx = C_x kappa and
Fy = -C_y alpha (ISO-W: a positive slip angle gives a negative side force), and the force
saturates at mu Fz. Slip stiffnesses scale with load: C = c * Fz.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

__all__ = ["BrushOutput", "brush_forces"]


class BrushOutput(NamedTuple):
    Fx: Tensor
    Fy: Tensor


def brush_forces(
    Fz: Tensor,
    kappa: Tensor,
    alpha: Tensor,
    mu: Tensor | float,
    cx: Tensor | float = 20.0,
    cy: Tensor | float = 12.0,
) -> BrushOutput:
    """Combined-slip brush model forces (ISO-W).

    Args:
        Fz: normal load, N (> 0).
        kappa: longitudinal slip ratio (> -1).
        alpha: slip angle, rad.
        mu: road friction coefficient (> 0).
        cx, cy: longitudinal and cornering stiffness per unit load, 1/unit slip
            (C_x = cx * Fz in N, C_y = cy * Fz in N/rad).
    """
    one_k = (1.0 + kappa).clamp(min=1e-3)  # kappa -> -1 is a locked wheel moving backwards
    sx = kappa / one_k
    sy = torch.tan(alpha) / one_k
    ux = cx * Fz * sx
    uy = cy * Fz * sy
    cap = 3.0 * mu * Fz
    mag = torch.sqrt(ux * ux + uy * uy + 1e-30)  # floor keeps the gradient finite at 0
    psi = (mag / cap).clamp(max=1.0)
    # F / |u| = mu Fz (3 psi - 3 psi^2 + psi^3) / (3 mu Fz psi) = 1 - psi + psi^2 / 3
    ratio = torch.where(mag / cap < 1.0, 1.0 - psi + psi * psi / 3.0, (mu * Fz) / mag)
    return BrushOutput(ratio * ux, -ratio * uy)
