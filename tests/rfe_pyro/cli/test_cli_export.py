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


def test_the_beyond_flag_is_rfe_estimates_in_both_formats(small_run: Path, small_dataset: Path,
                                                          tmp_path: Path, capsys) -> None:
    from rfe_pyro.data.state_range import StateRange
    from rfe_pyro.inference.export import FLAGGED_OUTPUTS, load_exported

    states = StateRange.from_dict(load_run(small_run).config["data"]["states"])
    df = pd.read_parquet(small_dataset / "test.parquet").iloc[::7].reset_index(drop=True)
    # rows beyond it every way (and the box's own edge, which is within), among rows within
    df.loc[0:9, "Fz"] *= 0.2
    df.loc[10:19, "Fz"] *= 3.0
    df.loc[20:29, "kappa"] = 1.5 * states.kappa_max
    df.loc[30:39, "alpha"] = -1.5 * states.alpha_max
    df.loc[40, "alpha"] = np.float32(states.alpha_max)
    d = TireData.from_frame(df, ("Fx", "Fy"))
    x = d.inputs.double().numpy()
    want = np.logical_or.reduce(list(states.beyond(x[:, 0], x[:, 1], x[:, 2]).values()))
    assert 40 <= want.sum() < len(df) / 2
    pt = tmp_path / "est.pt"
    assert main(["export", str(small_run), "--out", str(pt), "--quiet", "--flag-beyond"]) == 0
    assert "beyond the training states, flagged" in capsys.readouterr().out
    module, meta = load_exported(pt)
    assert meta["outputs"] == list(FLAGGED_OUTPUTS)
    with torch.no_grad():
        got = module(d.inputs, d.obs).double().numpy()
    assert np.array_equal(got[:, -1], want.astype(float))
    assert np.abs(got[:, :-1] - _want(small_run, df)).max() <= 1e-6  # the summary unchanged
    ort = pytest.importorskip("onnxruntime")
    onnx_path = tmp_path / "est.onnx"
    assert main(["export", str(small_run), "--out", str(onnx_path), "--quiet",
                 "--flag-beyond"]) == 0
    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    got = sess.run(None, {"inputs": d.inputs.numpy(), "forces": d.obs.numpy()})[0]
    assert np.array_equal(got[:, -1], want.astype(np.float32))


def test_the_beyond_flag_of_a_run_without_states_is_refused(small_run: Path, tmp_path: Path,
                                                            capsys, monkeypatch) -> None:
    import rfe_pyro.inference.workflow as workflow

    # an older run whose training file is gone (run_state_range's None: tested in
    # test_cli_estimate) cannot say its states
    monkeypatch.setattr(workflow, "run_state_range", lambda run: None)
    out = tmp_path / "est.pt"
    assert main(["export", str(small_run), "--out", str(out), "--flag-beyond"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "records no training states" in err[0] and not out.exists()
    assert main(["export", str(small_run), "--out", str(out), "--quiet"]) == 0  # without it


def test_export_refuses_an_unknown_format_and_an_existing_file(small_run: Path,
                                                               tmp_path: Path, capsys) -> None:
    assert main(["export", str(small_run), "--out", str(tmp_path / "e.zip")]) == 2
    (tmp_path / "mine.pt").write_text("not mine to lose")
    assert main(["export", str(small_run), "--out", str(tmp_path / "mine.pt")]) == 2
    assert (tmp_path / "mine.pt").read_text() == "not mine to lose"
    assert "pass --force" in capsys.readouterr().err
