from __future__ import annotations

import torch

from rfe_pyro.physics.brush import brush_forces


def test_linear_at_small_slip_with_stated_stiffness() -> None:
    fz = torch.tensor(5000.0, dtype=torch.float64)
    k = torch.tensor(1e-5, dtype=torch.float64)
    zero = torch.zeros((), dtype=torch.float64)
    fx, fy = brush_forces(fz, k, zero, mu=0.8, cx=20.0, cy=12.0)
    assert torch.isclose(fx / k, 20.0 * fz, rtol=1e-3)
    a = torch.tensor(1e-5, dtype=torch.float64)
    fx, fy = brush_forces(fz, zero, a, mu=0.8, cx=20.0, cy=12.0)
    assert torch.isclose(fy / a, -12.0 * fz, rtol=1e-3)  # ISO-W sign


def test_saturates_at_mu_fz_in_any_direction() -> None:
    fz = torch.full((5,), 4000.0, dtype=torch.float64)
    k = torch.tensor([0.5, -0.5, 0.0, 0.3, 0.9], dtype=torch.float64)
    a = torch.tensor([0.0, 0.0, 0.5, -0.3, 0.2], dtype=torch.float64)
    fx, fy = brush_forces(fz, k, a, mu=0.4)
    assert torch.allclose(torch.hypot(fx, fy), 0.4 * fz, rtol=1e-9)


def test_never_exceeds_friction_and_grows_with_mu() -> None:
    k = torch.linspace(-0.3, 0.3, 61, dtype=torch.float64)[:, None]
    a = torch.linspace(-0.2, 0.2, 41, dtype=torch.float64)
    lo = brush_forces(torch.tensor(3000.0, dtype=torch.float64), k, a, mu=0.3)
    hi = brush_forces(torch.tensor(3000.0, dtype=torch.float64), k, a, mu=0.9)
    assert (torch.hypot(*lo) <= 0.3 * 3000 * (1 + 1e-12)).all()
    assert (torch.hypot(*hi) >= torch.hypot(*lo) - 1e-9).all()


def test_gradient_finite_at_zero_slip() -> None:
    mu = torch.tensor(0.5, dtype=torch.float64, requires_grad=True)
    k = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    fx, fy = brush_forces(torch.full((3,), 4000.0, dtype=torch.float64), k, torch.zeros(3), mu)
    g = torch.autograd.grad((fx + fy).sum(), (mu, k))
    assert all(torch.isfinite(x).all() for x in g)
