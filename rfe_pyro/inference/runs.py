"""A trained run as a directory: config, normalized weights, history, loss curve.

Layout::

    RUN_DIR/config.json    what was built and how it was trained (specs, data, tire)
    RUN_DIR/model.pt       state_dict of the tire model (incl. the normalizer)
    RUN_DIR/guide.pt       state_dict of the guide
    RUN_DIR/baseline.pt    state_dict of the deterministic baseline (optional)
    RUN_DIR/tire.tir       the .tir that initialized a Magic Formula decoder (optional)
    RUN_DIR/history.json   loss history
    RUN_DIR/loss.png       loss curve
    RUN_DIR/manifest.json  kind "run", SHA-256 and size of every file above

Weights are read with ``torch.load(weights_only=True)`` (no arbitrary unpickling), and only
after their SHA-256 matches the manifest: a tampered, truncated or mismatched checkpoint is
refused with a message that says which file and why.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from rfe_pyro.data.jsonio import json_dumps
from rfe_pyro.data.outputs import MANIFEST, sha256_file

__all__ = ["CheckpointError", "save_run", "read_run", "LoadedRun", "FORMAT_VERSION",
           "TIMING_KEYS", "without_timing"]

FORMAT_VERSION = 2
#: files every run has; the manifest must list them
_REQUIRED = ("config.json", "model.pt", "guide.pt", "history.json")


class CheckpointError(RuntimeError):
    """A run directory that cannot be trusted or does not fit the model it describes."""


def save_run(run_dir: str | Path, *, config: Mapping[str, Any], model: nn.Module,
             guide: nn.Module, baseline: nn.Module | None = None,
             history: Mapping[str, Any] | None = None, tire_text: str | None = None,
             figures: Mapping[str, Any] | None = None) -> Path:
    """Write the files of a run into ``run_dir`` (a folder being built, see
    :func:`rfe_pyro.outputs.building`, which adds the manifest and swaps it into place)."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text(json.dumps(
        {"format_version": FORMAT_VERSION, **config}, indent=2, sort_keys=True) + "\n")
    torch.save(model.state_dict(), run_dir / "model.pt")
    torch.save(guide.state_dict(), run_dir / "guide.pt")
    if baseline is not None:
        torch.save(baseline.state_dict(), run_dir / "baseline.pt")
    if tire_text is not None:
        (run_dir / "tire.tir").write_text(tire_text)
    (run_dir / "history.json").write_text(json_dumps(history or {}, indent=1) + "\n")
    for name, fig in (figures or {}).items():
        fig.savefig(run_dir / name, dpi=110)
    return run_dir


def _manifest_files(run_dir: Path) -> dict[str, dict]:
    mf = run_dir / MANIFEST
    if not run_dir.is_dir():
        raise CheckpointError(f"{run_dir}: no such run directory")
    if not mf.exists():
        raise CheckpointError(f"{run_dir}: {MANIFEST} is missing; not a run directory "
                              "written by rfe train (or it was damaged)")
    try:
        manifest = json.loads(mf.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{mf}: unreadable manifest ({exc}); the run was damaged, "
                              "train it again") from None
    files = manifest.get("files") if isinstance(manifest, dict) else None
    if not isinstance(files, dict) or not all(
            isinstance(e, dict) and isinstance(e.get("sha256"), str)
            and isinstance(e.get("bytes"), int) for e in files.values()):
        raise CheckpointError(f"{mf}: malformed manifest (it needs a 'files' table of sha256 "
                              "and bytes per file); the run was damaged, train it again")
    if manifest.get("kind") != "run":
        raise CheckpointError(f"{mf}: this is the manifest of a {manifest.get('kind')!r} "
                              "output, not of a run")
    return files


def _verified(run_dir: Path) -> dict[str, dict]:
    files = _manifest_files(run_dir)
    missing = [n for n in _REQUIRED if n not in files]
    if missing:
        raise CheckpointError(f"{run_dir}/{MANIFEST}: does not list {', '.join(missing)}; "
                              "the manifest was edited or damaged, refusing the run")
    extra = sorted(p.name for p in run_dir.glob("*.pt") if p.name not in files)
    if extra:
        raise CheckpointError(f"{run_dir}: weights file(s) {', '.join(extra)} not in the "
                              f"manifest; refusing to load a run with unlisted weights")
    for name, entry in files.items():
        path = run_dir / name
        if not path.is_file():
            raise CheckpointError(f"{path}: listed in the manifest but missing")
        size = path.stat().st_size
        if size != entry["bytes"]:
            raise CheckpointError(f"{path}: {size} bytes, the manifest says {entry['bytes']}: "
                                  "the file is truncated or was changed")
        if sha256_file(path) != entry["sha256"]:
            raise CheckpointError(f"{path}: SHA-256 does not match the manifest: the file was "
                                  "modified after training; refusing to load it")
    return files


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
    """What :func:`read_run` returns."""

    config: dict
    model: nn.Module
    guide: nn.Module
    baseline: nn.Module | None
    history: dict
    run_dir: Path


def read_run(run_dir: str | Path,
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
    try:
        model, guide, baseline = build(config, run_dir)
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{run_dir}/config.json: cannot rebuild the run's modules "
                              f"({type(exc).__name__}: {exc}); was it written by another "
                              "version of rfe_pyro, or does it need a user part imported "
                              "first?") from None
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


#: what a run's history records about how and how fast it was computed, not what it
#: computed (wall-clock seconds, processes used): left out where two runs are compared
TIMING_KEYS = ("seconds", "waited", "beside", "workers")


def without_timing(history):
    """``history`` (a run's ``history.json``, or any part of it) without :data:`TIMING_KEYS`:
    equal for two runs of one seed however many processes or seconds each took."""
    if isinstance(history, dict):
        return {k: without_timing(v) for k, v in history.items() if k not in TIMING_KEYS}
    if isinstance(history, list):
        return [without_timing(v) for v in history]
    return history
