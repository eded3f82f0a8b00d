"""A trained run as a directory: config, normalized weights, history, loss curve.

Layout::

    RUN_DIR/config.json    what was built and how it was trained (specs, data, tire)
    RUN_DIR/model.pt       state_dict of the tire model (incl. the normalizer)
    RUN_DIR/guide.pt       state_dict of the guide
    RUN_DIR/baseline.pt    state_dict of the deterministic baseline (optional)
    RUN_DIR/tire.tir       the .tir that initialized a Magic Formula decoder (optional)
    RUN_DIR/history.json   loss history
    RUN_DIR/loss.png       loss curve
    RUN_DIR/manifest.json  SHA-256 and size of every file above

Weights are read with ``torch.load(weights_only=True)`` (no arbitrary unpickling), and only
after their SHA-256 matches the manifest: a tampered, truncated or mismatched checkpoint is
refused with a message that says which file and why.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import tempfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

__all__ = ["CheckpointError", "save_run", "load_run", "LoadedRun", "FORMAT_VERSION"]

FORMAT_VERSION = 1
_WEIGHTS = ("model.pt", "guide.pt", "baseline.pt")


class CheckpointError(RuntimeError):
    """A run directory that cannot be trusted or does not fit the model it describes."""


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def save_run(run_dir: str | Path, *, config: Mapping[str, Any], model: nn.Module,
             guide: nn.Module, baseline: nn.Module | None = None,
             history: Mapping[str, Any] | None = None, tire_text: str | None = None,
             figures: Mapping[str, Any] | None = None) -> Path:
    """Write a run directory atomically (a failure leaves the old one, or none)."""
    run_dir = Path(run_dir)
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{run_dir.name}.", dir=run_dir.parent))
    try:
        (tmp / "config.json").write_text(json.dumps(
            {"format_version": FORMAT_VERSION, **config}, indent=2, sort_keys=True) + "\n")
        torch.save(model.state_dict(), tmp / "model.pt")
        torch.save(guide.state_dict(), tmp / "guide.pt")
        if baseline is not None:
            torch.save(baseline.state_dict(), tmp / "baseline.pt")
        if tire_text is not None:
            (tmp / "tire.tir").write_text(tire_text)
        (tmp / "history.json").write_text(json.dumps(history or {}, indent=1) + "\n")
        for name, fig in (figures or {}).items():
            fig.savefig(tmp / name, dpi=110)
        files = sorted(p.name for p in tmp.iterdir())
        manifest = {n: {"sha256": _sha256(tmp / n), "bytes": (tmp / n).stat().st_size}
                    for n in files}
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
        if run_dir.exists():
            shutil.rmtree(run_dir / "eval", ignore_errors=True)
            for p in run_dir.iterdir():
                if p.is_file():
                    p.unlink()
        run_dir.mkdir(exist_ok=True)
        for p in tmp.iterdir():
            p.replace(run_dir / p.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return run_dir


def _verified(run_dir: Path) -> dict[str, dict]:
    mf = run_dir / "manifest.json"
    if not run_dir.is_dir():
        raise CheckpointError(f"{run_dir}: no such run directory")
    if not mf.exists():
        raise CheckpointError(f"{run_dir}: manifest.json is missing; not a run directory "
                              "written by rfe train (or it was damaged)")
    try:
        manifest = json.loads(mf.read_text())
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{mf}: unreadable manifest ({exc})") from None
    for name, entry in manifest.items():
        path = run_dir / name
        if not path.exists():
            raise CheckpointError(f"{path}: listed in the manifest but missing")
        size = path.stat().st_size
        if size != entry["bytes"]:
            raise CheckpointError(f"{path}: {size} bytes, the manifest says {entry['bytes']}: "
                                  "the file is truncated or was changed")
        if _sha256(path) != entry["sha256"]:
            raise CheckpointError(f"{path}: SHA-256 does not match the manifest: the file was "
                                  "modified after training; refusing to load it")
    return manifest


def _load_state(module: nn.Module, path: Path) -> None:
    try:
        state = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means: do not trust it
        raise CheckpointError(f"{path}: cannot be read as weights ({type(exc).__name__}: "
                              f"{exc})") from None
    try:
        module.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        msg = str(exc).splitlines()
        raise CheckpointError(f"{path}: does not match the model described by config.json: "
                              + " ".join(m.strip() for m in msg[1:4])) from None


@dataclass
class LoadedRun:
    """What :func:`load_run` returns."""

    config: dict
    model: nn.Module
    guide: nn.Module
    baseline: nn.Module | None
    history: dict
    run_dir: Path


def load_run(run_dir: str | Path,
             build: Callable[[dict, Path], tuple[nn.Module, nn.Module, nn.Module | None]],
             ) -> LoadedRun:
    """Verify a run directory, rebuild its modules with ``build(config, run_dir)`` (the
    caller's: rfe_pyro never imports concrete models) and load their weights."""
    run_dir = Path(run_dir)
    manifest = _verified(run_dir)
    config = json.loads((run_dir / "config.json").read_text())
    if config.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{run_dir}: format version {config.get('format_version')}, "
                              f"this rfe_pyro reads {FORMAT_VERSION}")
    model, guide, baseline = build(config, run_dir)
    _load_state(model, run_dir / "model.pt")
    _load_state(guide, run_dir / "guide.pt")
    if baseline is not None:
        if "baseline.pt" not in manifest:
            raise CheckpointError(f"{run_dir}: config asks for a baseline, baseline.pt absent")
        _load_state(baseline, run_dir / "baseline.pt")
    history = json.loads((run_dir / "history.json").read_text())
    model.eval()
    guide.eval()
    return LoadedRun(config, model, guide, baseline, history, run_dir)
