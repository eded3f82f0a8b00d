"""A simulated tire-test-trailer campaign like the paper's Jokkmokk field tests (Sec. IV-B).

One measured tire on a trailer towed at constant speed over homogeneous low-friction
surfaces. Each run holds one surface, one nominal load and one fixed slip angle, and brakes
the wheel in sweeps of negative longitudinal slip only (the trailer cannot drive it),
separated by free rolling, so that most samples sit at low slip and the slip angles are
discrete (paper Fig. 7). Forces come from the Magic Formula 6.1 tire with LMUX = LMUY = mu,
measured through the same sensor noise model as the maneuver simulator.

Surfaces (friction scale mu; the paper states about 0.42 for scraped ice and names ice,
soft packed snow and water without values, so the others are ours): wet ice 0.10, ice 0.20,
soft packed snow 0.30, scraped ice 0.42. Loads near the paper's 3142, 6427 and 9536 N.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd
import torch

from rfe_pyro.fields import check_kinds
from rfe_pyro.physics.magic_formula import magic_formula
from rfe_pyro.physics.tir import TireParams

__all__ = ["TrailerConfig", "SURFACES", "LOADS", "SLIP_ANGLES_DEG", "simulate_trailer"]

SURFACES = {"wet ice": 0.10, "ice": 0.20, "soft packed snow": 0.30, "scraped ice": 0.42}
LOADS = (3142.0, 6427.0, 9536.0)  # N, the paper's Fig. 9 levels
SLIP_ANGLES_DEG = (0.0, 0.5, 1.0, 2.0, 3.0, 4.0, 6.0)


@dataclass(frozen=True)
class TrailerConfig:
    """``sweeps`` braking sweeps per run, each to a peak slip drawn in ``peak_slip``, over
    ``sweep_s`` seconds down and up, with ``roll_s`` seconds of free rolling between them;
    ``test_fraction`` of the runs of every surface are held out as test runs."""

    seed: int = 0
    rate: float = 100.0
    speed: float = 8.0  # m/s, a towed trailer's
    sweeps: int = 3
    sweep_s: float = 2.0
    roll_s: float = 1.5
    peak_slip: tuple[float, float] = (0.05, 0.35)
    load_wobble: float = 0.03  # relative amplitude of the load's oscillation on the trailer
    test_fraction: float = 0.25
    surfaces: dict[str, float] = field(default_factory=lambda: dict(SURFACES))

    def __post_init__(self) -> None:
        check_kinds(self)  # a value of another kind is named before it is compared
        if not 10.0 <= self.rate <= 1000.0 or self.speed <= 0 or self.sweeps < 1:
            raise ValueError("trailer: rate in [10, 1000] Hz, speed > 0 and sweeps >= 1")
        if not 0 < self.peak_slip[0] < self.peak_slip[1] <= 1:
            raise ValueError("trailer: peak_slip must satisfy 0 < low < high <= 1")
        if not 0 < self.test_fraction < 1:
            raise ValueError("trailer: test_fraction must be in (0, 1)")


def _run_slip(cfg: TrailerConfig, rng: np.random.Generator) -> np.ndarray:
    """kappa(t) of one run: free rolling, then braking sweeps 0 -> -peak -> 0."""
    dt = 1.0 / cfg.rate
    parts = [np.zeros(int(cfg.roll_s / dt))]
    for _ in range(cfg.sweeps):
        peak = rng.uniform(*cfg.peak_slip)
        n = int(cfg.sweep_s / dt)
        # a slip ramp that spends more time at low slip, as a braking controller does
        s = np.sin(np.linspace(0, np.pi, n)) ** 2
        parts += [-peak * s, np.zeros(int(cfg.roll_s / dt))]
    return np.concatenate(parts)


def simulate_trailer(cfg: TrailerConfig, tire: TireParams, noise,
                     ) -> tuple[pd.DataFrame, pd.DataFrame, list[dict]]:
    """(train, test, runs) in the dataset schema (``wheel`` is "trailer"); ``noise`` is the
    maneuver simulator's :class:`~rfe_pyro.simulation.dataset.NoiseModel`."""
    rng = np.random.default_rng(np.random.SeedSequence(cfg.seed))
    frames: dict[str, list[pd.DataFrame]] = {"train": [], "test": []}
    runs: list[dict] = []
    run_id = 0
    for surface, mu in cfg.surfaces.items():
        combos = [(fz, a, sign) for fz in LOADS for a in SLIP_ANGLES_DEG
                  for sign in ((1,) if a == 0 else (1, -1))]
        order = rng.permutation(len(combos))
        n_test = max(1, round(cfg.test_fraction * len(combos)))
        for k, j in enumerate(order):
            fz0, a_deg, sign = combos[j]
            split = "test" if k < n_test else "train"
            kappa = _run_slip(cfg, rng)
            n = len(kappa)
            t = np.arange(n) / cfg.rate
            alpha = np.full(n, sign * np.deg2rad(a_deg))
            fz = fz0 * (1 + cfg.load_wobble * np.sin(2 * np.pi * rng.uniform(0.5, 2) * t
                                                     + rng.uniform(0, 2 * np.pi)))
            with torch.no_grad():
                out = magic_formula(tire, torch.tensor(fz), torch.tensor(kappa),
                                    torch.tensor(alpha), 0.0, Vx=cfg.speed, LMUX=mu, LMUY=mu,
                                    dtype=torch.float64)
            true = {"kappa": kappa, "alpha": alpha, "Fz": fz, "Fx": out.Fx.numpy(),
                    "Fy": out.Fy.numpy(), "Mz": out.Mz.numpy()}

            meas = noise.measure(true, rng)
            frames[split].append(pd.DataFrame({
                "run_id": np.full(n, run_id, dtype=np.int32),
                "maneuver": f"trailer/{surface}", "wheel": "trailer", "t": t,
                "mu": np.full(n, mu), **meas, "vx": np.full(n, cfg.speed),
                **{f"{k}_true": v for k, v in true.items()}}))
            runs.append({"run_id": run_id, "split": split, "maneuver": f"trailer/{surface}",
                         "samples": n, "end": "completed", "v0": cfg.speed,
                         "mu_levels": [mu], "load_N": fz0, "slip_angle_deg": sign * a_deg})
            run_id += 1
    return (pd.concat(frames["train"], ignore_index=True),
            pd.concat(frames["test"], ignore_index=True), runs)
