"""One seed, one run: byte-identical weights in fresh processes for every decoder and both
ELBOs, and a resumed training equal to an uninterrupted one."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from rfe_pyro.cli import main
from rfe_pyro.inference.runs import without_timing

_SCRIPT = r"""
import hashlib, json, sys
from pathlib import Path
import pandas as pd, torch
from guides import GuideSpec
from models import ModelSpec
from rfe_pyro import train_run
from rfe_pyro.physics.tir import default_tire_path, read_tir
from rfe_pyro.inference.train_config import TrainConfig
from rfe_pyro.inference.runs import without_timing
from tests.helpers import synthetic

torch.set_num_threads(1)
d = synthetic(1024, runs=8)
df = pd.DataFrame({"kappa": d.inputs[:, 0], "alpha": d.inputs[:, 1], "Fz": d.inputs[:, 2],
                   "Fx": d.obs[:, 0], "Fy": d.obs[:, 1], "mu": d.mu, "run_id": d.run_id})
out = Path(sys.argv[1])
res = {}
for decoder in ("mlp", "mf", "hybrid", "brush"):
    for elbo in ("meanfield", "trace"):
        run = out / f"{decoder}-{elbo}"
        train_run(df, run, ModelSpec(decoder=decoder), GuideSpec(),
                  TrainConfig(steps=40, batch_size=128, val_every=10, lr=3e-3, elbo=elbo,
                              progress=False), tire=read_tir(default_tire_path()))
        hist = without_timing(json.loads((run / "history.json").read_text()))
        res[run.name] = {n: hashlib.sha256((run / n).read_bytes()).hexdigest()
                         for n in ("model.pt", "guide.pt", "baseline.pt")}
        res[run.name]["history"] = hist
print(json.dumps(res, sort_keys=True))
"""


def _train_all(out: Path) -> dict:
    root = Path(__file__).resolve().parents[3]
    proc = subprocess.run([sys.executable, "-c", _SCRIPT, str(out)], capture_output=True,
                          text=True, cwd=root, check=False)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_same_seed_gives_byte_identical_runs_in_fresh_processes(tmp_path: Path) -> None:
    a, b = _train_all(tmp_path / "a"), _train_all(tmp_path / "b")
    assert set(a) == {f"{d}-{e}" for d in ("mlp", "mf", "hybrid", "brush")
                      for e in ("meanfield", "trace")}
    assert a == b
    # and the seed matters: not every run is the same
    assert len({v["guide.pt"] for v in a.values()}) == len(a)


def _weights(run: Path) -> dict[str, bytes]:
    return {n: (run / n).read_bytes() for n in ("model.pt", "guide.pt", "baseline.pt")}


def test_resume_equals_uninterrupted(small_dataset: Path, tmp_path: Path, monkeypatch,
                                     capsys) -> None:
    from tests.helpers import interrupt_training_at

    argv = ["train", "--recipe", "paper",
            str(small_dataset), "--steps", "300", "--checkpoint-every", "100",
            "--quiet", "--seed", "3"]
    assert main([*argv, "--out", str(tmp_path / "full")]) == 0
    interrupt_training_at(monkeypatch, 230)
    out = tmp_path / "cut"
    assert main([*argv, "--out", str(out)]) == 130
    assert "--resume" in capsys.readouterr().err
    assert not out.exists() and (tmp_path / ".cut.checkpoint" / "checkpoint.pt").is_file()
    monkeypatch.undo()
    assert main(["train", "--resume", str(out)]) == 0
    assert _weights(out) == _weights(tmp_path / "full")
    h1 = json.loads((out / "history.json").read_text())
    h2 = json.loads((tmp_path / "full" / "history.json").read_text())
    assert without_timing(h1) == without_timing(h2)
    assert not (tmp_path / ".cut.checkpoint").exists()


def _default_parts(data):
    """The default model and guide for ``data``."""
    from guides import GuideSpec, build_guide
    from models import ModelSpec, build_model
    from rfe_pyro.nets import Normalizer

    norm = Normalizer(2).fit(data.inputs, data.obs)
    model = build_model(ModelSpec(), norm)
    return model, build_guide(GuideSpec(), norm, model.prior, model.label_sigma)


def test_diverged_fit_raises() -> None:
    from rfe_pyro.inference.svi import fit
    from rfe_pyro.inference.train_config import TrainConfig, TrainingError
    from tests.helpers import synthetic

    data = synthetic(2048, runs=8)
    with pytest.raises(TrainingError, match=r"diverged.*1e\+06"):
        fit(*_default_parts(data), data, TrainConfig(steps=100, lr=1e6, val_every=20,
                                                     progress=False))


def test_fit_that_does_not_carry_over_is_named() -> None:
    """Held-out runs the training runs do not predict (their forces point the other way) are
    refused with their own message, not called a divergence; held-out runs from the
    training distribution pass."""
    from rfe_pyro.data.tensors import TireData
    from rfe_pyro.inference.svi import fit
    from rfe_pyro.inference.train_config import TrainConfig, TrainingError
    from tests.helpers import synthetic

    data = synthetic(2048, runs=8)
    held = synthetic(512, seed=1, runs=2)
    far = TireData(held.inputs, -held.obs, held.mu, held.run_id + 100, held.observe)
    config = TrainConfig(steps=400, val_every=100, progress=False)
    with pytest.raises(TrainingError, match=r"does not carry over.*the 2 held-out run\(s\) "
                                            r"are not predicted from the 8 training run"):
        fit(*_default_parts(data), data, config, val=far)
    res = fit(*_default_parts(data), data, config, val=held)
    assert res.val_loss[-1] < res.val_loss0
