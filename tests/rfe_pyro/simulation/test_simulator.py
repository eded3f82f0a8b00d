"""Physics sanity, determinism and split counts of the maneuver simulator."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from rfe_pyro.physics.magic_formula import magic_formula
from rfe_pyro.simulation.dataset import (
    SPLITS,
    SimConfig,
    draw_programs,
    simulate_dataset,
    summary_table,
    write_dataset,
)
from rfe_pyro.simulation.maneuvers import MANEUVERS, make_program
from rfe_pyro.simulation.vehicle import VehicleParams, simulate

# one worker runs the module, so its simulated dataset (the fixture below) is built once
pytestmark = pytest.mark.xdist_group("simulator")

COUNTS = {"train": {"SS": 1, "B/A": 1, "Slalom18": 1, "CBM": 1, "SIS": 1},
          "test": {"HSW": 1, "CHB": 1}}


@pytest.fixture(scope="module")
def sim():
    cfg = SimConfig(seed=3, split_counts=COUNTS)
    return cfg, *simulate_dataset(cfg, progress=False)


def test_split_counts_paper_scale() -> None:
    progs = draw_programs(SimConfig(scale="paper"))
    assert len(progs) == 129
    for split in ("train", "test"):
        got = pd.Series([p.maneuver for s, p in progs if s == split]).value_counts().to_dict()
        assert got == SPLITS["paper"][split]
    totals = pd.Series([p.maneuver for _, p in progs]).value_counts()
    assert totals["B/A"] == 17 and totals["CBM"] == 22 and totals["HSW"] == 10
    assert set(totals.index) == set(MANEUVERS)


def test_meta_records_split_and_tire(sim) -> None:
    cfg, train, test, meta = sim
    assert {m: v["runs"] for m, v in meta["split"]["train"].items()} == COUNTS["train"]
    assert {m: v["runs"] for m, v in meta["split"]["test"].items()} == COUNTS["test"]
    assert len(meta["tire_front"]["sha256"]) == 64
    assert meta["noise"]["force_std"] == 100.0
    # the kernels' instruction set, which a byte comparison across machines must match
    assert meta["versions"]["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert set(train.run_id).isdisjoint(set(test.run_id))


def test_forces_within_friction_limit_of_each_wheel(sim, tire) -> None:
    _, train, test, _ = sim
    df = pd.concat([train, test])
    col = {c: torch.tensor(df[c].to_numpy()) for c in ("Fz_true", "kappa_true", "alpha_true",
                                                        "mu")}
    o = magic_formula(tire, col["Fz_true"], col["kappa_true"], col["alpha_true"],
                      LMUX=col["mu"], LMUY=col["mu"])
    fz = df.Fz_true.to_numpy()
    # per direction within the tire's peak (+7 % for MF's vertical shifts SVx, SVy)
    assert (df.Fx_true.abs().to_numpy() <= 1.07 * o.mux.numpy() * fz).all()
    assert (df.Fy_true.abs().to_numpy() <= 1.07 * o.muy.numpy() * fz).all()
    # resultant: MF 6.1 combined-slip weights act on absolute slips, so on low friction both
    # components can peak together; never beyond sqrt(2) of the peak
    res = np.hypot(df.Fx_true, df.Fy_true) / (np.maximum(o.mux.numpy(), o.muy.numpy()) * fz)
    assert res.max() <= 1.45


def test_vertical_loads_sum_to_weight(sim) -> None:
    _, train, _, _ = sim
    total = train.groupby(["run_id", "t"]).Fz_true.sum()
    weight = VehicleParams().mass * 9.81
    assert np.allclose(total, weight, rtol=1e-9)
    # and the load moves: more load on the outer wheels when cornering
    assert train.Fz_true.std() > 200


def test_most_samples_at_low_excitation(sim) -> None:
    _, train, test, _ = sim
    table = summary_table(train, test)
    share = table.set_index(["split", "maneuver"]).low_excitation
    assert share["train", "all"] > 0.5
    assert 0.0 < share["test", "all"] < 1.0


def test_larger_slips_on_low_friction(tire) -> None:
    rng = np.random.default_rng(7)
    base = make_program("SIS", rng)
    on = [dataclasses.replace(base, mu_left=np.full_like(base.mu_left, mu),
                              mu_right=np.full_like(base.mu_right, mu)) for mu in (1.0, 0.3)]
    res = simulate(on, tire, tire, progress=False)
    both = res.active[0] & res.active[1]
    a_hi = np.abs(res.alpha[0][both]).mean()
    a_lo = np.abs(res.alpha[1][both]).mean()
    assert a_lo > 1.2 * a_hi


def test_spin_out_ends_cleanly(tire) -> None:
    rng = np.random.default_rng(0)
    prog = make_program("HSW", rng)
    prog = dataclasses.replace(prog, v0=30.0, v_ref=np.full_like(prog.v_ref, 30.0),
                               steer=prog.steer * 0.09 / np.abs(prog.steer).max(),
                               mu_left=np.full_like(prog.mu_left, 0.4),
                               mu_right=np.full_like(prog.mu_right, 0.4))
    res = simulate([prog], tire, tire, progress=False)
    assert res.end_reason == ["spun out"]
    n = res.active[0].sum()
    assert 0 < n < len(prog.steer)
    assert np.isfinite(res.Fy[0][res.active[0]]).all()


@pytest.mark.parametrize("rear", ["same", "other"])
def test_the_traced_step_gives_the_eager_bytes(tire, rear: str) -> None:
    # at 10 Hz, a run of each path kind (open loop, lane change, slalom, circle), braking,
    # and a run that spins out; "other": a rear tire of other grip, the sub-step's
    # two-tire branch
    rng = np.random.default_rng(4)
    progs = [make_program(m, rng, rate=10.0) for m in ("SS", "LC-ISO", "Slalom18", "SSR",
                                                        "CBM", "HSW")]
    progs[-1] = dataclasses.replace(progs[-1], v0=30.0, v_ref=np.full_like(progs[-1].v_ref, 30.0))
    back = tire if rear == "same" else dataclasses.replace(
        tire, values={**tire.values, "PDX1": 0.8 * tire.values["PDX1"],
                      "PDY1": 0.8 * tire.values["PDY1"]})
    traced, eager = (simulate(progs, tire, back, rate=10.0, progress=False, jit=jit)
                     for jit in (True, False))
    assert traced.end_reason == eager.end_reason
    for name in traced._fields:
        if name != "end_reason":
            a, b = getattr(traced, name), getattr(eager, name)
            assert a.tobytes() == b.tobytes(), name
    assert {"completed", "spun out"} <= set(traced.end_reason)


def test_same_seed_gives_byte_identical_files(tmp_path: Path) -> None:
    counts = {"train": {"SS": 1}, "test": {"BC": 1}}
    paths = []
    for name, seed in (("a", 5), ("b", 5), ("c", 6)):  # at 10 Hz: a tenth of the time
        cfg = SimConfig(seed=seed, rate=10.0, split_counts=counts)
        paths.append(write_dataset(tmp_path / name, *simulate_dataset(cfg, progress=False)))
    for f in ("train.parquet", "test.parquet", "meta.json"):
        assert (paths[0] / f).read_bytes() == (paths[1] / f).read_bytes()
    assert (paths[0] / "train.parquet").read_bytes() != (paths[2] / "train.parquet").read_bytes()
    assert json.loads((paths[0] / "meta.json").read_text())["seed"] == 5


def test_continuous_friction_is_not_on_the_grid() -> None:
    progs = draw_programs(SimConfig(mu_mode="continuous", scale="small"))
    mus = np.concatenate([p.mu_left for _, p in progs])
    assert mus.min() >= 0.1 and mus.max() <= 1.0
    assert np.mean(np.isclose(mus * 10, np.round(mus * 10))) < 0.2


@pytest.mark.parametrize("kwargs, message", [
    ({"scale": "huge"}, "scale must be"),
    ({"mu_mode": "ice"}, "mu_mode"),
    ({"rate": 1.0}, "rate"),
    ({"split_counts": {"train": {"XX": 1}, "test": {}}}, "unknown maneuver"),
    ({"split_counts": {"train": {}, "test": {}}}, "no runs"),
])
def test_config_validation(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        SimConfig(**kwargs)


def test_unknown_maneuver() -> None:
    with pytest.raises(ValueError, match="unknown maneuver 'Drift'"):
        make_program("Drift", np.random.default_rng(0))


def test_failed_write_leaves_nothing(tmp_path: Path, sim) -> None:
    _, train, test, meta = sim
    bad = dict(meta, not_json=object())
    with pytest.raises(TypeError):
        write_dataset(tmp_path / "out", train, test, bad)
    assert not (tmp_path / "out").exists()
    assert list(tmp_path.iterdir()) == []


def test_continuous_split_friction_is_uniform_on_both_sides() -> None:
    # the oracle's prior on continuous data is U(0.1, 1); split roads must keep each side
    # exactly that (no atom at 0.1 from clipping) and the sides clearly apart
    from scipy import stats

    from rfe_pyro.simulation.maneuvers import _road

    rng = np.random.default_rng(0)
    pairs = [_road(rng, 1e4, "continuous", True)[1:] for _ in range(300)]
    left = np.concatenate([p[0] for p in pairs])
    right = np.concatenate([p[1] for p in pairs])
    for side in (left, right):
        assert side.min() >= 0.1 and side.max() <= 1.0 and (side == 0.1).mean() < 0.001
        assert stats.kstest((side - 0.1) / 0.9, "uniform").pvalue > 0.01
    gap = np.abs(left - right)
    assert gap.min() >= 0.3 - 1e-4 and gap.max() <= 0.6 + 1e-4
    # and the check cuts the other way: the old clipped construction fails it
    clipped = np.clip(left - rng.uniform(0.3, 0.7, len(left)), 0.1, 1.0)
    assert (clipped == 0.1).mean() > 0.05
    assert stats.kstest((clipped - 0.1) / 0.9, "uniform").pvalue < 0.01
