"""`rfe export`: the exported estimator equals the run's posterior to 1e-6 on test rows and
loads in a process that has only torch (or onnxruntime)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from rfe_pyro import load_run
from rfe_pyro.cli import main
from rfe_pyro.data.tensors import TireData
from rfe_pyro.inference.export import OUTPUTS, PosteriorSummary

_LOAD_WITH_TORCH_ONLY = r"""
import json, sys, numpy as np, pandas as pd, torch
extra = {"rfe_meta.json": ""}
est = torch.jit.load(sys.argv[1], _extra_files=extra)
meta = json.loads(extra["rfe_meta.json"])
df = pd.read_parquet(sys.argv[2])
x = torch.tensor(df[meta["inputs"]].to_numpy(), dtype=torch.float32)
f = torch.tensor(df[meta["forces"]].to_numpy(), dtype=torch.float32)
np.save(sys.argv[3], est(x, f).detach().numpy())
assert not any(m.split(".")[0] in ("rfe_pyro", "models", "guides", "pyro") for m in sys.modules)
"""


def _want(run_dir: Path, df: pd.DataFrame) -> np.ndarray:
    run = load_run(run_dir)
    d = TireData.from_frame(df, tuple(run.config["model"]["observe"]))
    with torch.no_grad():
        return PosteriorSummary(run.guide).eval()(d.inputs, d.obs).double().numpy()


def test_torchscript_export_matches_and_needs_only_torch(small_run: Path, small_dataset: Path,
                                                          tmp_path: Path) -> None:
    out = tmp_path / "est.pt"
    assert main(["export", str(small_run), "--out", str(out), "--quiet"]) == 0
    rows = tmp_path / "rows.parquet"
    df = pd.read_parquet(small_dataset / "test.parquet").iloc[::7]
    df.to_parquet(rows)
    got = tmp_path / "got.npy"
    subprocess.run([sys.executable, "-c", _LOAD_WITH_TORCH_ONLY, str(out), str(rows),
                    str(got)], check=True, cwd=tmp_path)
    assert np.abs(np.load(got) - _want(small_run, df)).max() <= 1e-6
    from rfe_pyro.inference.export import load_exported

    _, meta = load_exported(out)
    assert meta["outputs"] == list(OUTPUTS) and meta["guide"] == "amortized"
    assert meta["axes"].startswith("ISO-W")  # what a deployment feeds it cannot be checked
    # nor can a deployment ask the run where its estimates are extrapolations
    assert meta["training_states"] == load_run(small_run).config["data"]["states"]


def test_onnx_export_matches(small_run: Path, small_dataset: Path, tmp_path: Path) -> None:
    ort = pytest.importorskip("onnxruntime")
    out = tmp_path / "est.onnx"
    assert main(["export", str(small_run), "--out", str(out), "--quiet"]) == 0
    df = pd.read_parquet(small_dataset / "test.parquet").iloc[::7]
    d = TireData.from_frame(df, ("Fx", "Fy"))
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    got = sess.run(None, {"inputs": d.inputs.numpy(), "forces": d.obs.numpy()})[0]
    assert np.abs(got - _want(small_run, df)).max() <= 1e-6
    assert "rfe_meta.json" in {p.key for p in __import__("onnx").load(str(out)).metadata_props}


def test_export_refuses_an_unknown_format_and_an_existing_file(small_run: Path,
                                                               tmp_path: Path, capsys) -> None:
    assert main(["export", str(small_run), "--out", str(tmp_path / "e.zip")]) == 2
    (tmp_path / "mine.pt").write_text("not mine to lose")
    assert main(["export", str(small_run), "--out", str(tmp_path / "mine.pt")]) == 2
    assert (tmp_path / "mine.pt").read_text() == "not mine to lose"
    assert "pass --force" in capsys.readouterr().err
