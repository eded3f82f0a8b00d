"""`rfe estimate` on a log: every row gets its per-sample and fused posterior; streaming in
chunks gives the same answer as one pass; CSV and Parquet both work."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from rfe_pyro.cli import main

COLUMNS = ("mu_mean", "mu_sd", "mu_q05", "mu_q50", "mu_q95", "excitation", "mu_fused_mean",
           "mu_fused_sd", "mu_fused_q05", "mu_fused_q50", "mu_fused_q95")


@pytest.fixture
def log(small_dataset: Path, tmp_path: Path) -> Path:
    df = pd.read_parquet(small_dataset / "test.parquet")
    runs = df["run_id"].unique()[:2]
    path = tmp_path / "log.csv"
    df[df["run_id"].isin(runs)].to_csv(path, index=False)
    return path


def test_estimate_writes_every_row_with_its_posteriors(small_run: Path, log: Path,
                                                       tmp_path: Path, capsys) -> None:
    out, fig, summ = tmp_path / "est.parquet", tmp_path / "mu.png", tmp_path / "s.json"
    assert main(["estimate", str(small_run), "--data", str(log), "--out", str(out),
                 "--plot", str(fig), "--summary", str(summ), "--quiet"]) == 0
    est, src = pd.read_parquet(out), pd.read_csv(log)
    assert len(est) == len(src) and set(COLUMNS) <= set(est.columns)
    assert np.array_equal(est["mu"], src["mu"]) and np.array_equal(est["t"], src["t"])
    assert (est["mu_q05"] < est["mu_q50"]).all() and (est["mu_q50"] < est["mu_q95"]).all()
    assert (est["mu_fused_q05"] <= est["mu_fused_q95"]).all() and (est["mu_fused_sd"] > 0).all()
    # fusion gains: the fused sd is below the per-sample one once a wheel has seen data
    late = est.groupby(["run_id", "wheel"]).tail(200)
    assert late["mu_fused_sd"].median() < late["mu_sd"].median()
    s = json.loads(summ.read_text())
    assert s["rows"] == len(src) and 0 <= s["fused_coverage_90"] <= 1
    assert fig.stat().st_size > 10_000 and "fused MAE" in capsys.readouterr().out


def test_chunked_streaming_equals_one_pass(small_run: Path, log: Path, tmp_path: Path) -> None:
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    base = ["estimate", str(small_run), "--data", str(log), "--quiet", "--block", "8"]
    assert main([*base, "--out", str(a), "--chunk-rows", "100000"]) == 0
    assert main([*base, "--out", str(b), "--chunk-rows", "1001"]) == 0  # mid-block chunks
    ea, eb = pd.read_csv(a), pd.read_csv(b)
    assert np.allclose(ea["mu_mean"], eb["mu_mean"])
    assert np.allclose(ea["mu_fused_mean"], eb["mu_fused_mean"], atol=1e-9)


def test_vehicle_fusion_and_no_fusion(small_run: Path, log: Path, tmp_path: Path) -> None:
    v, n = tmp_path / "v.parquet", tmp_path / "n.parquet"
    base = ["estimate", str(small_run), "--data", str(log), "--quiet"]
    assert main([*base, "--out", str(v), "--fuse", "vehicle"]) == 0
    assert main([*base, "--out", str(n), "--fuse", "none"]) == 0
    ev, en = pd.read_parquet(v), pd.read_parquet(n)
    # all wheels of a run share one filter: at one time stamp their fused values nearly agree
    spread = ev.groupby(["run_id", "t"])["mu_fused_mean"].agg(np.ptp)
    assert spread.median() < 0.02
    assert "mu_fused_mean" not in en.columns and len(en) == len(ev)
