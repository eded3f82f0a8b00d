"""The paper's 12 handling maneuvers (Table I) as driver programs with seeded variants.

A :class:`Program` is what the driver does in one run: an open-loop steering program (road
wheel angle, rad), a speed reference for the speed controller, a brake deceleration request
that overrides it, optionally a path to follow (lane change, slalom) or a circle to hold
(steady-state cornering), and the road: friction patches along the travelled distance, with
separate left and right values for split-friction runs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["MANEUVERS", "Program", "make_program", "FRICTION_LEVELS"]

MANEUVERS: tuple[str, ...] = (
    "B/A", "LC-ISO", "SSR", "SIS", "SS", "Slalom18", "Slalom36", "CB", "CHB", "CBM", "BC", "HSW",
)
FRICTION_LEVELS = tuple(np.round(np.arange(1, 11) / 10, 1).tolist())  # the paper's 0.1..1.0

PATH_NONE, PATH_LANE_CHANGE, PATH_SLALOM, PATH_CIRCLE = 0, 1, 2, 3


@dataclass(frozen=True)
class Program:
    """One run's driver program and road, sampled at ``rate`` Hz for ``duration`` s."""

    maneuver: str
    duration: float
    v0: float  # initial speed, m/s
    steer: np.ndarray  # open-loop road wheel angle per sample, rad
    v_ref: np.ndarray  # speed reference per sample, m/s
    brake: np.ndarray  # brake deceleration request per sample, m/s^2 (0 = speed control)
    patch_ends: np.ndarray  # travelled distance where each patch ends, m
    mu_left: np.ndarray  # friction of each patch under the left wheels
    mu_right: np.ndarray  # ... and under the right wheels
    path: int = PATH_NONE
    path_a: float = 0.0  # lane offset or slalom amplitude (m), or circle radius (m)
    path_b: float = 0.0  # slalom cone spacing (m)

    def __post_init__(self) -> None:
        n = len(self.steer)
        if not (len(self.v_ref) == len(self.brake) == n):
            raise ValueError("steer, v_ref and brake must have one value per sample")
        if len(self.patch_ends) == 0 or not (len(self.mu_left) == len(self.mu_right)
                                             == len(self.patch_ends)):
            raise ValueError("a program needs at least one friction patch")
        if np.any(self.mu_left <= 0) or np.any(self.mu_right <= 0):
            raise ValueError("road friction must be > 0")


def _road(rng: np.random.Generator, length: float, mu_mode: str, split: bool,
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Patches of 40-150 m; friction from the 10 levels or uniform on [0.1, 1]."""
    ends: list[float] = []
    s = 0.0
    while s < length:
        s += rng.uniform(40.0, 150.0)
        ends.append(s)
    ends[-1] = max(ends[-1], length) + 1e6  # the last patch runs on

    def draw(n: int) -> np.ndarray:
        if mu_mode == "continuous":
            return np.round(rng.uniform(0.1, 1.0, n), 4)
        return rng.choice(np.asarray(FRICTION_LEVELS), n)

    left = draw(len(ends))
    if split and mu_mode == "continuous":
        # the other side: the first shifted by 0.3-0.6 around the range [0.1, 1] taken as a
        # circle, so both sides stay exactly uniform on [0.1, 1] (the oracle's prior) and
        # differ by 0.3-0.6. Clipping a difference at 0.1 instead put 4 % of all test rows
        # on an atom at 0.1 and made the oracle cover 66/92/95 % instead of 68/95/99 %.
        shift = rng.uniform(0.3, 0.6, len(ends))
        right = np.round(0.1 + np.mod(left - 0.1 + shift, 0.9), 4)
        if rng.random() < 0.5:
            left, right = right, left
    elif split:  # one side on a clearly lower friction than the other
        right = np.clip(left - rng.uniform(0.3, 0.7, len(ends)), 0.1, 1.0)
        right = np.maximum(np.round(right, 1), 0.1)
        if rng.random() < 0.5:
            left, right = right, left
    else:
        right = left.copy()
    return np.asarray(ends), left, right


def _smooth_step(t: np.ndarray, t0: float, rise: float) -> np.ndarray:
    u = np.clip((t - t0) / rise, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * u)


def make_program(maneuver: str, rng: np.random.Generator, rate: float = 100.0,
                 mu_mode: str = "discrete") -> Program:
    """Draw one variant of ``maneuver`` (variants of Table I: speeds, amplitudes, ...)."""
    if maneuver not in MANEUVERS:
        raise ValueError(f"unknown maneuver {maneuver!r}; choose from {', '.join(MANEUVERS)}")
    if mu_mode not in ("discrete", "continuous"):
        raise ValueError(f"mu mode must be 'discrete' or 'continuous', got {mu_mode!r}")
    u = rng.uniform
    path, pa, pb = PATH_NONE, 0.0, 0.0
    split = False
    if maneuver == "B/A":  # accelerate, then brake; minor steering in some variants
        v0, dur = u(8, 20), u(9, 13)
        t = np.arange(int(dur * rate)) / rate
        t_acc = u(3, 5)
        v_ref = np.where(t < t_acc, v0 + 8.0 * t, v0)
        brake = np.where(t >= t_acc, u(2, 9), 0.0)
        steer = u(0, 0.02) * np.sin(2 * np.pi * u(0.2, 0.5) * t) * (rng.random() < 0.5)
    elif maneuver == "LC-ISO":  # ISO 3888-1 double lane change, path following
        v0, dur = u(12, 24), 7.0
        t = np.arange(int(dur * rate)) / rate
        v_ref, brake, steer = np.full_like(t, v0), np.zeros_like(t), np.zeros_like(t)
        if rng.random() < 0.5:  # braking in the lane (Table I note d)
            brake = np.where(t > u(3.5, 5), u(2, 5), 0.0)
        path, pa = PATH_LANE_CHANGE, 3.5
    elif maneuver == "SSR":  # steady-state radius, speed slowly increased
        v0, dur = u(6, 10), u(18, 26)
        t = np.arange(int(dur * rate)) / rate
        v_ref = v0 + u(0.4, 0.9) * t
        brake, steer = np.zeros_like(t), np.zeros_like(t)
        path, pa = PATH_CIRCLE, u(40, 100) * rng.choice([-1.0, 1.0])
    elif maneuver == "SIS":  # sine steering while accelerating
        v0, dur = u(12, 25), u(10, 14)
        t = np.arange(int(dur * rate)) / rate
        v_ref = v0 + u(0.0, 0.6) * t
        steer = u(0.02, 0.06) * np.sin(2 * np.pi * u(0.2, 1.0) * t) * _smooth_step(t, 0.5, 1.0)
        brake = np.zeros_like(t)
    elif maneuver == "SS":  # steering step; entry and final speed
        v0, dur = u(12, 25), u(8, 10)
        t = np.arange(int(dur * rate)) / rate
        v_final = v0 + u(-6, 4)
        v_ref = v0 + (v_final - v0) * _smooth_step(t, 3.0, 4.0)
        steer = rng.choice([-1.0, 1.0]) * u(0.02, 0.07) * _smooth_step(t, 1.0, 0.25)
        brake = np.zeros_like(t)
    elif maneuver in ("Slalom18", "Slalom36"):
        spacing = 18.0 if maneuver == "Slalom18" else 36.0
        v0 = u(9, 15) if spacing == 18.0 else u(14, 22)
        dur = (20 + 8 * spacing) / v0 + 2.0
        t = np.arange(int(dur * rate)) / rate
        v_ref, brake, steer = np.full_like(t, v0), np.zeros_like(t), np.zeros_like(t)
        path, pa, pb = PATH_SLALOM, (1.2 if spacing == 18.0 else 2.0) * u(0.8, 1.2), spacing
    elif maneuver in ("CB", "CHB", "CBM"):  # steady cornering, then brake
        v0, dur = u(12, 22), u(7, 10)
        t = np.arange(int(dur * rate)) / rate
        steer = rng.choice([-1.0, 1.0]) * u(0.02, 0.06) * _smooth_step(t, 0.5, 1.0)
        decel = {"CB": u(1.5, 3.5), "CHB": u(6, 10), "CBM": u(3, 8)}[maneuver]
        t_brake = u(2.5, 4.0)
        brake = np.where(t >= t_brake, decel, 0.0)
        v_ref = np.full_like(t, v0)
        split = maneuver == "CBM"
    elif maneuver == "BC":  # hard braking with minor steering
        v0, dur = u(15, 28), u(6, 9)
        t = np.arange(int(dur * rate)) / rate
        brake = np.where(t >= u(0.5, 1.5), u(5, 10), 0.0)
        steer = u(0.005, 0.02) * np.sin(2 * np.pi * u(0.3, 0.8) * t)
        v_ref = np.full_like(t, v0)
    else:  # HSW: sine with dwell at high speed (NHTSA FMVSS 126 style)
        v0, dur = u(24, 34), 6.0
        t = np.arange(int(dur * rate)) / rate
        f, amp, dwell = u(0.5, 0.8), u(0.03, 0.09), u(0.3, 0.6)
        period, t0 = 1.0 / f, 1.0
        tau = t - t0
        steer = np.where((tau >= 0) & (tau < 0.75 * period), np.sin(2 * np.pi * f * tau), 0.0)
        steer = np.where((tau >= 0.75 * period) & (tau < 0.75 * period + dwell), -1.0, steer)
        after = tau - 0.75 * period - dwell
        steer = np.where((after >= 0) & (after < 0.25 * period),
                         -np.cos(2 * np.pi * f * after), steer)
        steer = amp * steer * rng.choice([-1.0, 1.0])
        v_ref, brake = np.full_like(t, v0), np.zeros_like(t)
    length = float(np.max(v_ref)) * dur + 50.0
    ends, left, right = _road(rng, length, mu_mode, split)
    return Program(maneuver=maneuver, duration=len(t) / rate, v0=float(v0),
                   steer=np.asarray(steer, float), v_ref=np.asarray(v_ref, float),
                   brake=np.asarray(brake, float), path=path, path_a=float(pa),
                   path_b=float(pb), patch_ends=ends, mu_left=left, mu_right=right)
