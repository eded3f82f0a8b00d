"""Golden tests against MFeval (useMode 111) and differentiability checks."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch

from rfe_pyro.physics.magic_formula import magic_formula

OUT = {"Fx": "Fx_N", "Fy": "Fy_N", "Mz": "Mz_Nm", "mux": "mux", "muy": "muy",
       "Kxk": "Kxk_N", "Kya": "Kya_Nprad"}


def _run(tire, df: pd.DataFrame, dtype: torch.dtype):
    def col(c: str) -> torch.Tensor:
        return torch.tensor(df[c].to_numpy(), dtype=dtype)

    return magic_formula(tire, col("Fz_N"), col("kappa"), col("alpha_rad"), col("gamma_rad"),
                         col("Vx_mps"), col("LMUX"), col("LMUY"))


def test_golden_table_shape(golden) -> None:
    assert len(golden) == 1833


@pytest.mark.parametrize("name", ["Fx", "Fy", "Mz"])
def test_golden_float64_every_row(tire, golden, name: str) -> None:
    out = _run(tire, golden, torch.float64)
    err = np.abs(getattr(out, name).numpy() - golden[OUT[name]].to_numpy())
    assert err.max() <= 1e-6, f"{name}: worst row {err.argmax()} off by {err.max():.3g}"


@pytest.mark.parametrize("name", ["Fx", "Fy", "Mz"])
def test_golden_float32_every_row(tire, golden, name: str) -> None:
    out = _run(tire, golden, torch.float32)
    assert getattr(out, name).dtype == torch.float32
    ref = golden[OUT[name]].to_numpy()
    err = np.abs(getattr(out, name).double().numpy() - ref)
    tol = np.maximum(1e-4 * np.abs(ref), 0.5)
    assert (err <= tol).all(), f"{name}: {(err > tol).sum()} rows outside tolerance"


def test_golden_pure_slip_coefficients(tire, golden) -> None:
    pure = golden[(golden.kappa == 0) | (golden.alpha_rad == 0)]
    pure = pure[(pure.gamma_rad == 0) & (pure.LMUX == 1)]
    assert len(pure) > 100
    out = _run(tire, pure, torch.float64)
    for name in ("mux", "muy", "Kxk", "Kya"):
        ref = pure[OUT[name]].to_numpy()
        np.testing.assert_allclose(getattr(out, name).numpy(), ref, rtol=1e-12, atol=1e-9)


def test_a_wrong_coefficient_fails_the_golden_check(tire, golden) -> None:
    # the golden comparison must be able to fail: perturb one coefficient slightly
    t2 = tire.with_values(PCY1=tire["PCY1"] * 1.001)
    err = np.abs(_run(t2, golden, torch.float64).Fy.numpy() - golden.Fy_N.to_numpy())
    assert err.max() > 1e-6


def test_broadcasting_and_friction_grid(tire) -> None:
    mu = torch.linspace(0.1, 1.0, 10, dtype=torch.float64)[:, None]
    kappa = torch.linspace(-0.1, 0.1, 7, dtype=torch.float64)
    out = magic_formula(tire, 5000.0, kappa, 0.05, LMUX=mu, LMUY=mu)
    assert out.Fx.shape == (10, 7)
    peak = out.Fx.abs().amax(dim=1)
    assert torch.all(peak[1:] >= peak[:-1])  # more friction, more force


def test_zero_speed_gives_zero_force(tire) -> None:
    out = magic_formula(tire, 5000.0, torch.tensor([0.1], dtype=torch.float64), 0.1, Vx=0.0)
    assert out.Fx.abs().item() < 1e-9 and out.Fy.abs().item() < 1e-9


def test_low_speed_reduction_is_continuous(tire) -> None:
    vx = torch.tensor([0.999999, 1.0, 1.000001], dtype=torch.float64) * tire["VXLOW"]
    out = magic_formula(tire, 5000.0, 0.05, 0.05, Vx=vx)
    assert torch.allclose(out.Fx, out.Fx[1], rtol=1e-4)
    assert torch.allclose(out.Fy, out.Fy[1], rtol=1e-4)


def test_unknown_coefficient_override(tire) -> None:
    with pytest.raises(KeyError, match="NOPE"):
        magic_formula(tire, 5000.0, 0.0, 0.0, coefficients={"NOPE": 1.0})


def test_gradients_match_finite_differences(tire) -> None:
    kappa = torch.tensor([0.02, -0.1, 0.0, 0.3], dtype=torch.float64)
    alpha = torch.tensor([0.01, 0.05, 0.0, -0.2], dtype=torch.float64)

    def forces(lmux: torch.Tensor, pdy1: torch.Tensor) -> torch.Tensor:
        o = magic_formula(tire, 6000.0, kappa, alpha, LMUX=lmux, LMUY=0.8,
                          coefficients={"PDY1": pdy1})
        return torch.stack([o.Fx, o.Fy, o.Mz])

    lmux = torch.tensor(0.6, dtype=torch.float64, requires_grad=True)
    pdy1 = torch.tensor(tire["PDY1"], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(forces, (lmux, pdy1), eps=1e-6, atol=1e-5, rtol=1e-4)
    g_mu, g_pdy1 = torch.autograd.grad(forces(lmux, pdy1).sum(), (lmux, pdy1))
    assert torch.isfinite(g_mu) and torch.isfinite(g_pdy1)
    assert g_mu.abs() > 0 and g_pdy1.abs() > 0


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_forces_alone_are_the_same_bytes_with_their_gradients(tire, golden, dtype) -> None:
    # moment=False skips the aligning moment only: the forces, the friction coefficients
    # and the stiffnesses keep every bit, and so do the forces' gradients (what a decoder
    # observing Fx and Fy trains through), on every golden row
    def col(c: str) -> torch.Tensor:
        return torch.tensor(golden[c].to_numpy(), dtype=dtype)

    def run(moment: bool):
        lmux = col("LMUX").requires_grad_(True)
        pdx1 = torch.tensor(tire["PDX1"], dtype=dtype, requires_grad=True)
        o = magic_formula(tire, col("Fz_N"), col("kappa"), col("alpha_rad"),
                          col("gamma_rad"), col("Vx_mps"), lmux, col("LMUY"),
                          coefficients={"PDX1": pdx1}, moment=moment)
        grads = torch.autograd.grad((o.Fx * 0.3 + o.Fy).sum(), (lmux, pdx1))
        return o, grads

    (full, g_full), (forces, g_forces) = run(True), run(False)
    assert forces.Mz is None and full.Mz is not None
    for name in ("Fx", "Fy", "mux", "muy", "Kxk", "Kya"):
        assert torch.equal(getattr(full, name), getattr(forces, name)), name
        assert getattr(forces, name).shape == full.Fx.shape
    assert all(torch.equal(a, b) for a, b in zip(g_full, g_forces, strict=True))
