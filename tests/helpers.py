"""Small synthetic tire data for fast model tests: brush-model forces with noise."""

from __future__ import annotations

import torch

from rfe_pyro.data.tensors import TireData
from rfe_pyro.physics.brush import brush_forces

#: one fusion setting for ``rfe fusion-fit``: what its reading of the data needs, at a grid's
#: least cost
FUSION_GRID = ["--temper", "1", "--drift", "0.01", "--hazard", "0.001", "--floor", "0.01"]


def synthetic(n: int = 512, seed: int = 0, observe: tuple[str, ...] = ("Fx", "Fy"),
              runs: int = 8, pure_slip: bool = False, one_sided: bool = False) -> TireData:
    """``n`` rows of brush forces with 100 N noise; ``pure_slip``: alternate rows with
    alpha = 0 and kappa = 0, so that no row has combined slip; ``one_sided``: every slip
    positive (driving and turning one way only)."""
    g = torch.Generator().manual_seed(seed)
    mu = 0.1 + 0.9 * torch.rand(n, generator=g)
    # log-uniform slips: most rows at low excitation, as in driving data
    kappa = torch.sign(torch.randn(n, generator=g)) * 10 ** (-4 + 3.3 * torch.rand(n, generator=g))
    alpha = torch.sign(torch.randn(n, generator=g)) * 10 ** (-4 + 3.3 * torch.rand(n, generator=g))
    fz = 2500 + 5000 * torch.rand(n, generator=g)
    if one_sided:
        kappa, alpha = kappa.abs(), alpha.abs()
    if pure_slip:
        even = torch.arange(n) % 2 == 0
        alpha, kappa = torch.where(even, 0.0, alpha), torch.where(even, kappa, 0.0)
    fx, fy = brush_forces(fz, kappa, alpha, mu)
    forces = [fx, fy, 0.02 * fy][: len(observe)]
    obs = torch.stack(forces, -1) + 100 * torch.randn(n, len(observe), generator=g)
    run = torch.arange(n) % runs
    return TireData(torch.stack([kappa, alpha, fz], -1), obs, mu, run, observe)


def resign(run, name: str) -> None:
    """Update the manifest entry of ``name`` so that only the content check remains (as
    someone editing a run by hand might)."""
    import hashlib
    import json

    manifest = json.loads((run / "manifest.json").read_text())
    raw = (run / name).read_bytes()
    manifest["files"][name] = {"sha256": hashlib.sha256(raw).hexdigest(), "bytes": len(raw)}
    (run / "manifest.json").write_text(json.dumps(manifest))


def tree_state(root) -> dict:
    """{relative path: (bytes, SHA-256)} of every file below ``root``: to show that a
    command changed nothing."""
    import hashlib
    from pathlib import Path

    root = Path(root)
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}



def interrupt_training_at(monkeypatch, call: int) -> None:
    """Make the fit's ``svi_loss`` raise KeyboardInterrupt (Ctrl-C mid-fit) at its
    ``call``-th call; ``monkeypatch.undo()`` restores it."""
    import rfe_pyro.inference.svi as svi

    real, calls = svi.svi_loss, {"n": 0}

    def interrupted(*a, **k):
        calls["n"] += 1
        if calls["n"] == call:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(svi, "svi_loss", interrupted)
