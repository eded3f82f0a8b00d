"""Two-track (four-wheel) vehicle with load transfer, wheel spin dynamics and MF tires.

Planar body (vx, vy, yaw rate r, pose), four wheels with spin dynamics, quasi-static
longitudinal and lateral load transfer, front steering, rear-wheel drive with an open
differential, brakes split front/rear. A simple wheel-slip controller (ABS releasing the
brake between kappa = -0.12 and -0.25, traction control cutting drive torque between
kappa = 0.10 and 0.25) keeps slips in the range of a modern car; stability control is absent,
so a car can still spin out on low friction, as in the paper's maneuvers. Tires are the
Magic Formula at each wheel with road friction entering as LMUX = LMUY = mu of the patch
under that wheel. All runs advance together, vectorized; a run
ends when its program ends, it stops (vx < 2 m/s), spins out (|sideslip| > 0.35 rad) or
leaves its path by more than 6 m.

The wheel spin equation is stiff at 100 Hz; it is integrated linearly-implicitly with the
tire's slip stiffness Kxk as the Jacobian (stable at any step; exact in the linear range), the
body with semi-implicit Euler at ``substeps`` sub-steps per sample.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor
from tqdm.auto import tqdm

from rfe_pyro.fields import check_kinds
from rfe_pyro.physics.magic_formula import magic_formula
from rfe_pyro.physics.tir import TireParams
from rfe_pyro.simulation.maneuvers import PATH_CIRCLE, PATH_LANE_CHANGE, PATH_SLALOM, Program

__all__ = ["VehicleParams", "SimResult", "simulate"]

G = 9.81


@dataclass(frozen=True)
class VehicleParams:
    """A mid-size rear-driven car (SI units)."""

    mass: float = 1700.0
    yaw_inertia: float = 2900.0
    lf: float = 1.30  # CG to front axle
    lr: float = 1.50  # CG to rear axle
    track: float = 1.60
    cg_height: float = 0.50
    wheel_inertia: float = 1.2
    rolling_radius: float = 0.38
    drag: float = 0.45  # 0.5 rho Cd A, N/(m/s)^2
    max_power: float = 220e3  # W at the wheels
    max_drive_force: float = 9000.0
    brake_front_share: float = 0.65

    def __post_init__(self) -> None:
        check_kinds(self)  # a value of another kind, NaN or infinity, named first
        for name in ("mass", "yaw_inertia", "lf", "lr", "track", "cg_height", "wheel_inertia",
                     "rolling_radius", "max_power", "max_drive_force"):
            if getattr(self, name) <= 0:
                raise ValueError(f"VehicleParams.{name} must be > 0")
        if not 0 <= self.brake_front_share <= 1:
            raise ValueError("VehicleParams.brake_front_share must be in [0, 1]")

    @property
    def wheelbase(self) -> float:
        return self.lf + self.lr


class SimResult(NamedTuple):
    """Noise-free wheel states per run, sample and wheel: arrays of shape (runs, T, 4)."""

    t: np.ndarray  # (T,)
    active: np.ndarray  # (runs, T) bool: sample belongs to the run
    mu: np.ndarray
    kappa: np.ndarray
    alpha: np.ndarray
    Fz: np.ndarray
    Fx: np.ndarray
    Fy: np.ndarray
    Mz: np.ndarray
    vx: np.ndarray  # wheel-centre forward speed in the wheel frame, m/s
    end_reason: list[str]


def _path_y(kind: torch.Tensor, a: torch.Tensor, b: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Lateral reference y(x) of the lane-change and slalom paths (x from the start)."""
    def ramp(u: torch.Tensor) -> torch.Tensor:
        return 0.5 - 0.5 * torch.cos(torch.pi * u.clamp(0, 1))

    # ISO 3888-1: 15 m entry, 30 m to the offset lane, 25 m in it, 25 m back
    lc = a * (ramp((x - 15.0) / 30.0) - ramp((x - 70.0) / 25.0))
    xs = x - 20.0
    sl = a * torch.sin(torch.pi * xs / b.clamp(min=1.0)) * ((xs > 0) & (xs < 8 * b))
    return torch.where(kind == PATH_LANE_CHANGE, lc, torch.where(kind == PATH_SLALOM, sl, 0.0))


def _traced(fn: Callable[..., tuple[Tensor, ...]], example: tuple[Tensor, ...],
            ) -> Callable[..., tuple[Tensor, ...]]:
    """``fn`` traced on ``example`` into a TorchScript graph. Its Python control flow
    depends on the configuration only (which tires, the run count), never on a tensor's
    values, so the trace is exact. The tracer's deprecation and constant-capture warnings
    are expected here and silenced here only."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        return torch.jit.trace(fn, example, check_trace=False)


def simulate(programs: list[Program], tire_front: TireParams, tire_rear: TireParams,
             vehicle: VehicleParams = VehicleParams(), rate: float = 100.0, substeps: int = 4,
             progress: bool = True, jit: bool = True) -> SimResult:
    """Simulate every program; return the wheel states at ``rate`` Hz.

    With ``jit`` the sub-step runs as one traced TorchScript graph (:func:`_traced`): the
    same kernels in the same order, so the same bytes as without it (tested), about twice
    as fast, since at a few dozen wheels per call the time is torch's per-call overhead."""
    if rate <= 0 or substeps < 1:
        raise ValueError("rate must be > 0 and substeps >= 1")
    f64 = torch.float64
    R = len(programs)
    T = max(len(p.steer) for p in programs)

    def pad(arrs: list[np.ndarray]) -> torch.Tensor:
        out = np.zeros((R, T))
        for i, a in enumerate(arrs):
            out[i, : len(a)] = a
            out[i, len(a):] = a[-1]
        return torch.as_tensor(out, dtype=f64)

    steer_p, vref_p, brake_p = (pad([getattr(p, k) for p in programs])
                                for k in ("steer", "v_ref", "brake"))
    n_samples = torch.tensor([len(p.steer) for p in programs])
    path = torch.tensor([p.path for p in programs])
    pa = torch.tensor([p.path_a for p in programs], dtype=f64)
    pb = torch.tensor([p.path_b for p in programs], dtype=f64)
    P = max(len(p.patch_ends) for p in programs)
    ends = torch.full((R, P), 1e9, dtype=f64)
    mu_side = torch.ones((R, P, 2), dtype=f64)
    for i, p in enumerate(programs):
        k = len(p.patch_ends)
        ends[i, :k] = torch.as_tensor(p.patch_ends)
        mu_side[i, :k, 0] = torch.as_tensor(p.mu_left)
        mu_side[i, :k, 1] = torch.as_tensor(p.mu_right)

    vp = vehicle
    L = vp.wheelbase
    xw = torch.tensor([vp.lf, vp.lf, -vp.lr, -vp.lr], dtype=f64)
    yw = torch.tensor([vp.track / 2, -vp.track / 2, vp.track / 2, -vp.track / 2], dtype=f64)
    side = torch.tensor([0, 1, 0, 1])
    fz_static = vp.mass * G * torch.tensor([vp.lr, vp.lr, vp.lf, vp.lf], dtype=f64) / (2 * L)
    front = torch.tensor([True, True, False, False])
    brake_share = torch.tensor([vp.brake_front_share] * 2 + [1 - vp.brake_front_share] * 2,
                               dtype=f64) / 2
    Re = vp.rolling_radius
    dt = 1.0 / (rate * substeps)
    same_tire = tire_front.values == tire_rear.values

    v0 = torch.tensor([p.v0 for p in programs], dtype=f64)
    vx, vy, r = v0.clone(), torch.zeros(R, dtype=f64), torch.zeros(R, dtype=f64)
    X, Y, psi = torch.zeros(R, dtype=f64), torch.zeros(R, dtype=f64), torch.zeros(R, dtype=f64)
    s_dist = torch.zeros(R, dtype=f64)
    omega = (v0 / Re)[:, None].repeat(1, 4)
    ax = torch.zeros(R, dtype=f64)
    ay = torch.zeros(R, dtype=f64)
    integ = torch.zeros(R, dtype=f64)
    kappa_prev = torch.zeros((R, 4), dtype=f64)
    alive = torch.ones(R, dtype=torch.bool)
    reason = ["completed"] * R
    rec = {k: torch.zeros((R, T, 4), dtype=f64) for k in
           ("mu", "kappa", "alpha", "Fz", "Fx", "Fy", "Mz", "vx")}
    active = torch.zeros((R, T), dtype=torch.bool)

    def end(mask: torch.Tensor, why: str) -> None:
        for i in torch.nonzero(mask & alive).flatten().tolist():
            reason[i] = why
        alive.logical_and_(~mask)

    share = torch.tensor([vp.lr, vp.lr, vp.lf, vp.lf], dtype=f64) / L
    load_sign_x = torch.where(front, -1.0, 1.0)
    load_sign_y = torch.where(side == 0, -1.0, 1.0)
    side_idx = side.expand(R, 4)[..., None]
    steered_path = (path == PATH_LANE_CHANGE) | (path == PATH_SLALOM)

    def substep(steer: Tensor, vref: Tensor, brake: Tensor, vx: Tensor, vy: Tensor,
                r: Tensor, X: Tensor, Y: Tensor, psi: Tensor, s_dist: Tensor, omega: Tensor,
                ax: Tensor, ay: Tensor, integ: Tensor, kappa_prev: Tensor,
                ) -> tuple[Tensor, ...]:
        """One sub-step: the state after it (12 tensors, in the arguments' order from vx)
        and the wheel states at its start (mu, alpha, Fz, Fx, Fy, Mz, vx; kappa is the
        state's last)."""
        # --- driver ---
        cos_p, sin_p = torch.cos(psi), torch.sin(psi)
        look = (0.9 * vx).clamp(min=6.0)
        y_tgt = _path_y(path, pa, pb, X + look)
        eta = torch.atan2(y_tgt - Y, look) - psi  # pure pursuit
        delta = torch.where(steered_path, torch.atan(2 * L * torch.sin(eta) / look), steer)
        radius = torch.where(path == PATH_CIRCLE, pa, 1e9)
        delta_c = L / radius + 0.3 * (vx / radius - r)
        delta = torch.where(path == PATH_CIRCLE, delta_c, delta).clamp(-0.5, 0.5)
        err = vref - vx
        integ = integ + dt * err
        f_req = vp.mass * (1.5 * err + 0.3 * integ)
        f_req = torch.minimum(f_req, (vp.max_power / vx.clamp(min=1.0)).clamp(
            max=vp.max_drive_force))
        f_req = f_req.clamp(min=-0.3 * vp.mass * G)
        braking = brake > 0
        t_drive = torch.where(braking, 0.0, f_req.clamp(min=0.0)) * Re / 2
        f_brake = torch.where(braking, vp.mass * brake, (-f_req).clamp(min=0.0))
        t_brake = f_brake[:, None] * Re * brake_share
        t_brake = t_brake * ((kappa_prev + 0.25) / 0.13).clamp(0.0, 1.0)  # ABS
        tcs = (1.0 - (kappa_prev - 0.10) / 0.15).clamp(0.0, 1.0)  # traction control
        t_wheel = torch.where(front, 0.0, t_drive[:, None] * tcs) - t_brake
        # --- loads (quasi-static transfer from the last accelerations) ---
        dfz_x = vp.mass * ax * vp.cg_height / L / 2
        dfz_y = vp.mass * ay * vp.cg_height / vp.track
        fz = fz_static + load_sign_x * dfz_x[:, None] + load_sign_y * dfz_y[:, None] * share
        fz = fz.clamp(min=50.0)
        # --- wheel kinematics, slips (ISO-W) ---
        dw = torch.where(front, delta[:, None], 0.0)
        vxi = vx[:, None] - r[:, None] * yw
        vyi = vy[:, None] + r[:, None] * xw
        cd, sd = torch.cos(dw), torch.sin(dw)
        vxw = vxi * cd + vyi * sd
        vyw = -vxi * sd + vyi * cd
        vden = vxw.abs().clamp(min=0.5)
        kappa = (Re * omega - vxw) / vden
        alpha = torch.atan(vyw / vden)
        idx = torch.searchsorted(ends, (s_dist[:, None] + xw).contiguous()).clamp(max=P - 1)
        mu = torch.gather(mu_side, 1, idx[..., None].expand(-1, -1, 2))
        mu = torch.gather(mu, 2, side_idx).squeeze(-1)
        if same_tire:
            Fx, Fy, Mz, _, _, Kxk, _ = magic_formula(tire_front, fz, kappa, alpha, 0.0, vxw,
                                                     mu, mu)
        else:
            of = magic_formula(tire_front, fz[:, :2], kappa[:, :2], alpha[:, :2], 0.0,
                               vxw[:, :2], mu[:, :2], mu[:, :2])
            orr = magic_formula(tire_rear, fz[:, 2:], kappa[:, 2:], alpha[:, 2:], 0.0,
                                vxw[:, 2:], mu[:, 2:], mu[:, 2:])
            Fx, Fy, Mz, Kxk = (torch.cat([getattr(of, n), getattr(orr, n)], 1)
                               for n in ("Fx", "Fy", "Mz", "Kxk"))
        # --- body dynamics ---
        fxb = Fx * cd - Fy * sd
        fyb = Fx * sd + Fy * cd
        ax = (fxb.sum(1) - vp.drag * vx * vx.abs()) / vp.mass
        ay = fyb.sum(1) / vp.mass
        mz_body = (xw * fyb - yw * fxb).sum(1) + Mz.sum(1)
        vx = vx + dt * (ax + r * vy)
        vy = vy + dt * (ay - r * vx)
        r = r + dt * mz_body / vp.yaw_inertia
        X = X + dt * (vx * cos_p - vy * sin_p)
        Y = Y + dt * (vx * sin_p + vy * cos_p)
        psi = psi + dt * r
        s_dist = s_dist + dt * torch.hypot(vx, vy)
        # --- wheel spin, linearly implicit in the slip ---
        jac = Re * Re * Kxk / vden
        omega_new = omega + dt * (t_wheel - Re * Fx) / (vp.wheel_inertia + dt * jac)
        omega = torch.where(t_brake > 0, omega_new.clamp(min=0.0), omega_new)
        return (vx, vy, r, X, Y, psi, s_dist, omega, ax, ay, integ, kappa,
                mu, alpha, fz, Fx, Fy, Mz, vxw)

    state = (vx, vy, r, X, Y, psi, s_dist, omega, ax, ay, integ, kappa_prev)
    step = _traced(substep, (steer_p[:, 0], vref_p[:, 0], brake_p[:, 0], *state)) if jit \
        else substep
    it = tqdm(range(T), desc="simulating", unit="sample", disable=not progress, leave=False,
              mininterval=0.5)
    with torch.no_grad():
        for k in it:
            end(n_samples <= k, "completed")
            if not alive.any():
                break
            inputs = (steer_p[:, k], vref_p[:, k], brake_p[:, k])
            for sub in range(substeps):
                out = step(*inputs, *state)
                state = out[:len(state)]
                if sub == 0:  # the state's last is kappa, then the wheels' other states
                    for key, val in zip(("kappa", "mu", "alpha", "Fz", "Fx", "Fy", "Mz", "vx"),
                                        out[len(state) - 1:], strict=True):
                        rec[key][:, k] = val
                    active[:, k] = alive
            vx, vy, X, Y, omega = state[0], state[1], state[3], state[4], state[7]
            end(vx < 2.0, "stopped")
            end(torch.atan2(vy, vx.abs()).abs() > 0.35, "spun out")
            off_path = steered_path & ((Y - _path_y(path, pa, pb, X)).abs() > 6.0)
            end(off_path, "left the path")
            bad = ~torch.isfinite(vx) | ~torch.isfinite(omega).all(1)
            end(bad, "numerical failure")
    t = np.arange(T) / rate
    return SimResult(t=t, active=active.numpy(), end_reason=reason,
                     **{k: v.numpy() for k, v in rec.items()})
