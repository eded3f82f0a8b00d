"""Classic Magic Formula curves: pure slip at three loads and three road frictions, and
combined slip (the paper's Fig. 1)."""

from __future__ import annotations

import torch
from matplotlib.figure import Figure

from rfe_pyro.physics.magic_formula import magic_formula
from rfe_pyro.physics.tir import TireParams

__all__ = ["plot_tire_curves"]


def plot_tire_curves(tire: TireParams, mus: tuple[float, ...] = (0.2, 0.5, 1.0)) -> Figure:
    """Six panels: Fx(kappa) and Fy(alpha) at 0.5/1/1.5 FNOMIN; the same at road frictions
    ``mus`` (LMUX = LMUY = mu) at FNOMIN; Fy(kappa) at fixed slip angles; Fy(kappa) at
    alpha = 4 deg on each road."""
    fz0 = tire.fnomin
    kappa = torch.linspace(-0.4, 0.4, 401, dtype=torch.float64)
    alpha = torch.linspace(-0.25, 0.25, 401, dtype=torch.float64)
    zero = torch.zeros(())
    fig = Figure(figsize=(13, 7.5), layout="constrained")
    ax = fig.subplots(2, 3)
    loads = (0.5 * fz0, fz0, 1.5 * fz0)
    for fz in loads:
        ax[0, 0].plot(kappa, magic_formula(tire, fz, kappa, zero).Fx / 1e3, label=f"Fz={fz:.0f} N")
        ax[0, 1].plot(alpha, magic_formula(tire, fz, zero, alpha).Fy / 1e3, label=f"Fz={fz:.0f} N")
    for mu in mus:
        lab = f"mu={mu:g}"
        ax[1, 0].plot(kappa, magic_formula(tire, fz0, kappa, zero, LMUX=mu, LMUY=mu).Fx / 1e3,
                      label=lab)
        ax[1, 1].plot(alpha, magic_formula(tire, fz0, zero, alpha, LMUX=mu, LMUY=mu).Fy / 1e3,
                      label=lab)
        ax[1, 2].plot(kappa, magic_formula(tire, fz0, kappa, 0.07, LMUX=mu, LMUY=mu).Fy / 1e3,
                      label=lab)
    for a in (0.02, 0.05, 0.1, 0.2):
        ax[0, 2].plot(kappa, magic_formula(tire, fz0, kappa, a).Fy / 1e3, label=f"alpha={a:g} rad")
    titles = [
        ("Pure longitudinal slip", "kappa [-]", "Fx [kN]"),
        ("Pure lateral slip", "alpha [rad]", "Fy [kN]"),
        ("Combined slip, mu = 1", "kappa [-]", "Fy [kN]"),
        (f"Fx on roads, Fz = {fz0:.0f} N", "kappa [-]", "Fx [kN]"),
        (f"Fy on roads, Fz = {fz0:.0f} N", "alpha [rad]", "Fy [kN]"),
        ("Combined slip on roads, alpha = 0.07 rad", "kappa [-]", "Fy [kN]"),
    ]
    for a_, (title, xl, yl) in zip(ax.flat, titles, strict=True):
        a_.set(title=title, xlabel=xl, ylabel=yl)
        a_.grid(alpha=0.3)
        a_.legend(fontsize=8)
    fig.suptitle(f"Magic Formula {tire.fittyp / 10:.1f}: {tire.source.split('/')[-1]} (ISO-W)")
    return fig
