"""The simulated dataset: the paper's split of 129 maneuver runs, sensor noise, files.

``simulate_dataset`` draws each run's program from its own child of the seed (so a run does
not change when others are added), simulates all runs together, adds sensor noise and
returns the train and test tables in the schema of :mod:`rfe_pyro.data_io` with the
noise-free twins ``<name>_true``. ``write_dataset`` writes ``train.parquet``,
``test.parquet`` and ``meta.json``; the same config gives byte-identical files.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from rfe_pyro.data.provenance import cpu_capability
from rfe_pyro.data.schema import LOW_EXCITATION, WHEELS
from rfe_pyro.fields import check_kinds
from rfe_pyro.physics.tir import TireParams, default_tire_path, read_tir
from rfe_pyro.simulation.maneuvers import MANEUVERS, Program, make_program
from rfe_pyro.simulation.vehicle import VehicleParams, simulate

if TYPE_CHECKING:
    from rfe_pyro.simulation.trailer import TrailerConfig

__all__ = ["NoiseModel", "SimConfig", "SPLITS", "draw_programs", "simulate_dataset",
           "write_dataset", "summary_table", "LOW_EXCITATION"]

#: Runs per maneuver and split, as in the paper (Sec. IV-A); "small" for tests and demos.
SPLITS: dict[str, dict[str, dict[str, int]]] = {
    "paper": {
        "train": {"B/A": 9, "CBM": 13, "LC-ISO": 6, "SIS": 9, "Slalom18": 8, "Slalom36": 7,
                  "SSR": 5, "SS": 8},
        "test": {"B/A": 8, "CBM": 9, "SSR": 5, "Slalom36": 2, "Slalom18": 2, "LC-ISO": 2,
                 "SIS": 1, "SS": 2, "CB": 8, "BC": 7, "HSW": 10, "CHB": 8},
    },
    "small": {
        "train": {"B/A": 2, "CBM": 2, "LC-ISO": 1, "SIS": 1, "Slalom18": 1, "Slalom36": 1,
                  "SSR": 1, "SS": 1},
        "test": {"B/A": 1, "CBM": 1, "SIS": 1, "CB": 1, "BC": 1, "HSW": 1, "CHB": 1},
    },
}


@dataclass(frozen=True)
class NoiseModel:
    """White Gaussian sensor noise (paper Sec. IV-A; Mz's std is ours)."""

    force_std: float = 100.0  # N, on Fx, Fy and Fz
    mz_std: float = 10.0  # N m
    slip_rel_std: float = 0.10  # fraction of |kappa| and |alpha|

    def __post_init__(self) -> None:
        check_kinds(self)  # a value of another kind, NaN or infinity, named first
        if min(self.force_std, self.mz_std, self.slip_rel_std) < 0:
            raise ValueError("noise standard deviations must be >= 0")

    def measure(self, true: dict[str, np.ndarray], rng: np.random.Generator,
                ) -> dict[str, np.ndarray]:
        """Measured kappa, alpha, Fz, Fx, Fy, Mz from the true ones (this draw order keeps
        a seed's datasets byte-identical)."""
        shape = true["Fx"].shape

        def slip(x: np.ndarray) -> np.ndarray:
            return x + self.slip_rel_std * np.abs(x) * rng.standard_normal(x.shape)

        meas = {
            "kappa": slip(true["kappa"]),
            "alpha": slip(true["alpha"]),
            "Fz": true["Fz"] + self.force_std * rng.standard_normal(shape),
            "Fx": true["Fx"] + self.force_std * rng.standard_normal(shape),
            "Fy": true["Fy"] + self.force_std * rng.standard_normal(shape),
            "Mz": true["Mz"] + self.mz_std * rng.standard_normal(shape),
        }
        # a noisy load can in principle dip below zero on a lifted wheel; keep it physical
        meas["Fz"] = np.maximum(meas["Fz"], 1.0)
        return meas


@dataclass(frozen=True)
class SimConfig:
    """What to simulate. Tire paths default to the shipped MF 6.1 tire."""

    seed: int = 0
    scale: str = "paper"
    mu_mode: str = "discrete"
    rate: float = 100.0
    tire_front: str | None = None
    tire_rear: str | None = None
    noise: NoiseModel = field(default_factory=NoiseModel)
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    #: runs per maneuver and split, overriding ``scale`` (e.g. {"train": {"SS": 2}, "test": {}})
    split_counts: dict[str, dict[str, int]] | None = None

    def __post_init__(self) -> None:
        check_kinds(self)  # a value of another kind is named before it is compared
        if self.scale not in SPLITS:
            raise ValueError(f"scale must be one of {sorted(SPLITS)}, got {self.scale!r}")
        if self.split_counts is not None:
            if set(self.split_counts) != {"train", "test"}:
                raise ValueError("split_counts needs exactly the keys 'train' and 'test'")
            for counts in self.split_counts.values():
                bad = [m for m, n in counts.items() if m not in MANEUVERS or n < 0]
                if bad:
                    raise ValueError(f"split_counts: unknown maneuver or negative count: {bad}")
            if sum(n for c in self.split_counts.values() for n in c.values()) == 0:
                raise ValueError("split_counts asks for no runs")
        if self.mu_mode not in ("discrete", "continuous"):
            raise ValueError(f"mu_mode must be 'discrete' or 'continuous', got {self.mu_mode!r}")
        if not 10.0 <= self.rate <= 1000.0:
            raise ValueError(f"rate must be in [10, 1000] Hz, got {self.rate}")
        if self.seed < 0:
            raise ValueError("seed must be >= 0")

    def tires(self) -> tuple[TireParams, TireParams]:
        front = read_tir(self.tire_front or default_tire_path())
        rear = read_tir(self.tire_rear) if self.tire_rear else front
        return front, rear


    @property
    def counts(self) -> dict[str, dict[str, int]]:
        return self.split_counts if self.split_counts is not None else SPLITS[self.scale]


def draw_programs(cfg: SimConfig) -> list[tuple[str, Program]]:
    """(split, program) of every run, each drawn from its own child of the seed."""
    out = []
    root = np.random.SeedSequence(cfg.seed)
    split_seeds = dict(zip(("train", "test"), root.spawn(2), strict=True))
    for split, counts in cfg.counts.items():
        per_maneuver = dict(zip(MANEUVERS, split_seeds[split].spawn(len(MANEUVERS)),
                                strict=True))
        for man, n in counts.items():
            for child in per_maneuver[man].spawn(n):
                out.append((split, make_program(man, np.random.default_rng(child), cfg.rate,
                                                cfg.mu_mode)))
    return out


def simulate_dataset(cfg: SimConfig, progress: bool = True, jit: bool = True,
                     ) -> tuple[pd.DataFrame, pd.DataFrame, dict]:
    """Simulate; return (train, test, meta). ``jit``: the vehicle's sub-step as a traced
    graph (the same bytes; see :func:`rfe_pyro.simulation.vehicle.simulate`)."""
    front, rear = cfg.tires()
    progs = draw_programs(cfg)
    res = simulate([p for _, p in progs], front, rear, cfg.vehicle, rate=cfg.rate,
                   progress=progress, jit=jit)
    rng = np.random.default_rng(np.random.SeedSequence(cfg.seed).spawn(3)[2])
    frames: dict[str, list[pd.DataFrame]] = {"train": [], "test": []}
    runs = []
    for i, (split, prog) in enumerate(progs):
        a = res.active[i]
        n = int(a.sum())
        true = {k: getattr(res, k)[i][a] for k in ("kappa", "alpha", "Fz", "Fx", "Fy", "Mz")}
        meas = cfg.noise.measure(true, rng)
        df = pd.DataFrame({
            "run_id": np.full(n * 4, i, dtype=np.int32),
            "maneuver": prog.maneuver,
            "wheel": np.tile(np.asarray(WHEELS), n),
            "t": np.repeat(res.t[: len(a)][a], 4),
            "mu": res.mu[i][a].ravel(),
            **{k: v.ravel() for k, v in meas.items()},
            "vx": res.vx[i][a].ravel(),
            **{f"{k}_true": v.ravel() for k, v in true.items()},
        })
        frames[split].append(df)
        runs.append({"run_id": i, "split": split, "maneuver": prog.maneuver,
                     "samples": n, "end": res.end_reason[i], "v0": round(prog.v0, 3),
                     "mu_levels": sorted({float(x) for x in np.unique(res.mu[i][a])})})
    empty = _empty_frame()
    train = pd.concat(frames["train"] or [empty], ignore_index=True)
    test = pd.concat(frames["test"] or [empty], ignore_index=True)
    meta = _meta(cfg, front, rear, runs, train, test)
    return train, test, meta


def _empty_frame() -> pd.DataFrame:
    cols = ["run_id", "maneuver", "wheel", "t", "mu", "kappa", "alpha", "Fz", "Fx", "Fy", "Mz",
            "vx"] + [f"{k}_true" for k in ("kappa", "alpha", "Fz", "Fx", "Fy", "Mz")]
    return pd.DataFrame({c: pd.Series(dtype=float) for c in cols}).astype(
        {"run_id": np.int32, "maneuver": object, "wheel": object})


def _meta(cfg: SimConfig, front: TireParams, rear: TireParams, runs: list[dict],
          train: pd.DataFrame, test: pd.DataFrame) -> dict:
    import pyro
    import torch

    from rfe_pyro._version import __version__

    def counts(df: pd.DataFrame) -> dict[str, dict[str, int]]:
        g = df.groupby("maneuver", sort=True)
        return {m: {"runs": int(x.run_id.nunique()), "rows": int(len(x))} for m, x in g}

    return {
        "seed": cfg.seed, "scale": cfg.scale, "mu_mode": cfg.mu_mode, "rate_hz": cfg.rate,
        "mu_label": "road friction scale: Magic Formula LMUX = LMUY = mu; the tire's peak "
                    "friction coefficient on that road is mu * mux0(Fz) (about 1.1-1.2 mu)",
        # copies of the tire files travel with the data, so the oracle exists for any tire
        "tire_front": {"file": Path(front.source).name, "sha256": front.sha256,
                       "copy": "tire_front.tir"},
        "tire_rear": {"file": Path(rear.source).name, "sha256": rear.sha256,
                      "copy": "tire_front.tir" if rear.sha256 == front.sha256
                      else "tire_rear.tir"},
        "noise": {**asdict(cfg.noise), "note": "white Gaussian; slip noise std is "
                  "slip_rel_std * |true value|; Fz, Fx, Fy std force_std; Mz std mz_std"},
        "vehicle": asdict(cfg.vehicle),
        "split": {"train": counts(train), "test": counts(test)},
        "runs": runs,
        "versions": {"rfe_pyro": __version__, "torch": torch.__version__.split("+")[0],
                     "pyro": pyro.__version__, "numpy": np.__version__,
                     "pandas": pd.__version__, "cpu_capability": cpu_capability()},
    }


def write_dataset(out_dir: str | Path, train: pd.DataFrame, test: pd.DataFrame,
                  meta: dict, *, force: bool = False, figures: dict | None = None,
                  tires: tuple[TireParams, TireParams] | None = None) -> Path:
    """Write train.parquet, test.parquet, meta.json, byte copies of the front and rear
    ``tires`` under the names meta.json gives them, and ``figures`` ({name: figure}) into
    ``out_dir``, all at once (see
    :func:`rfe_pyro.outputs.building`: a failure leaves the previous folder as it was;
    an earlier dataset is replaced only with ``force``)."""
    from rfe_pyro.data.outputs import building

    out = Path(out_dir)
    with building(out, "dataset", force, command="rfe simulate") as tmp:
        train.to_parquet(tmp / "train.parquet", index=False, compression="zstd")
        test.to_parquet(tmp / "test.parquet", index=False, compression="zstd")
        (tmp / "meta.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
        for key, tire in zip(("tire_front", "tire_rear"), tires or (), strict=False):
            shutil.copyfile(tire.source, tmp / meta[key]["copy"])
        for name, fig in (figures or {}).items():
            fig.savefig(tmp / name, dpi=110)
    return out


def summary_table(train: pd.DataFrame, test: pd.DataFrame) -> pd.DataFrame:
    """Rows, runs and share of low-excitation samples per maneuver and split."""
    rows = []
    for split, df in (("train", train), ("test", test)):
        low = (df.alpha_true.abs() < LOW_EXCITATION["alpha"]) & (
            df.kappa_true.abs() < LOW_EXCITATION["kappa"])
        for man, g in df.assign(low=low).groupby("maneuver", sort=True):
            rows.append({"split": split, "maneuver": man, "runs": g.run_id.nunique(),
                         "rows": len(g), "low_excitation": g.low.mean()})
        rows.append({"split": split, "maneuver": "all", "runs": df.run_id.nunique(),
                     "rows": len(df), "low_excitation": low.mean()})
    return pd.DataFrame(rows)


def simulate_trailer_dataset(cfg: SimConfig, trailer: TrailerConfig | None = None,
                             ) -> tuple[pd.DataFrame, pd.DataFrame, dict]:
    """The tire-test-trailer scenario (:mod:`rfe_pyro.simulation.trailer`) with the front
    tire and ``cfg``'s noise model; meta.json records the surfaces, loads and slip angles."""
    from rfe_pyro.simulation.trailer import (
        LOADS,
        SLIP_ANGLES_DEG,
        TrailerConfig,
        simulate_trailer,
    )

    trailer = trailer or TrailerConfig(seed=cfg.seed, rate=cfg.rate)
    front, _ = cfg.tires()
    train, test, runs = simulate_trailer(trailer, front, cfg.noise)
    meta = _meta(cfg, front, front, runs, train, test)
    meta.update({"scenario": "trailer", "mu_mode": "discrete", "scale": "trailer",
                 "surfaces": trailer.surfaces, "loads_N": list(LOADS),
                 "slip_angles_deg": list(SLIP_ANGLES_DEG), "speed_m_s": trailer.speed,
                 "vehicle": None})
    return train, test, meta
