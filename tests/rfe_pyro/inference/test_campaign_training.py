"""``rfe train LOGS/``: a campaign's folder of logs trained on as runs, the same bytes as the
same rows in one file, and the commands that read a run's training rows again read it."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pandas as pd
import pytest

from rfe_pyro import load_run
from rfe_pyro.cli import main
from rfe_pyro.inference.workflow import run_training_rows, training_file
from tests.helpers import FUSION_GRID, interrupt_training_at, tree_state

_TRAIN = ["--recipe", "paper", "--steps", "60", "--checkpoint-every", "20", "--no-baseline",
          "--quiet", "--seed", "1"]


def _campaign(small_dataset: Path, root: Path) -> tuple[Path, Path, pd.DataFrame]:
    """The small dataset's training rows thinned, one log per run (``run3.csv``; two of them
    compressed), and the same rows as one CSV whose ``run_id`` names the logs' runs."""
    train = pd.read_parquet(small_dataset / "train.parquet").iloc[::10]
    logs = root / "logs"
    logs.mkdir()
    parts = []
    for rid, rows in train.groupby("run_id", sort=True):
        name = f"run{rid}.csv" + (".gz" if rid in (2, 7) else "")
        rows.drop(columns="run_id").to_csv(logs / name, index=False)
        parts.append(rows.assign(run_id=f"run{rid}"))
    one = root / "one.csv"
    pd.concat(parts).to_csv(one, index=False)
    return logs, one, train


def test_a_campaign_trains_as_its_rows_in_one_file_do(small_dataset: Path, tmp_path: Path,
                                                      capsys) -> None:
    logs, one, train = _campaign(small_dataset, tmp_path)
    assert main(["train", str(logs), "--out", str(tmp_path / "c"), *_TRAIN]) == 0
    out = capsys.readouterr().out
    assert f"campaign {logs}: 10 logs, 10 runs\n" in out
    assert f"on {len(train):,} rows" in out
    assert main(["train", str(one), "--out", str(tmp_path / "f"), *_TRAIN]) == 0
    for name in ("model.pt", "guide.pt"):
        assert (tmp_path / "c" / name).read_bytes() == (tmp_path / "f" / name).read_bytes()
    entry = json.loads((tmp_path / "c" / "config.json").read_text())["data"]["files"]["train"]
    assert sorted(entry["logs"]) == sorted(p.name for p in logs.iterdir())
    # what reads the training rows again reads the campaign
    run = load_run(tmp_path / "c")
    assert training_file(run) == logs
    assert run_training_rows(run).of(train).all()
    # no test split in a campaign: rfe evaluate asks for one, and scores the one given
    capsys.readouterr()
    assert main(["evaluate", str(tmp_path / "c"), "--quiet"]) == 2
    (err,) = capsys.readouterr().err.strip().splitlines()
    assert err.endswith("the run records no test data (it was trained on a single file or a "
                        "campaign of logs); give --data")
    assert main(["evaluate", str(tmp_path / "c"), "--data", str(small_dataset / "test.parquet"),
                 "--max-rows", "2000", "--no-oracle", "--quiet"]) == 0
    # the fusion is fitted on the runs the fit held out: logs of the campaign
    fused = tmp_path / "fusion.json"
    assert main(["fusion-fit", str(tmp_path / "c"), "--out", str(fused), *FUSION_GRID,
                 "--quiet"]) == 0
    assert json.loads(fused.read_text())["rows"] > 0
    # a log changed: what needs the rows again does without (rfe estimate) or says which
    pd.read_csv(logs / "run4.csv").iloc[:-1].to_csv(logs / "run4.csv", index=False)
    assert training_file(load_run(tmp_path / "c")) is None


def test_a_resumed_campaign_run_reads_its_logs_again(small_dataset: Path, tmp_path: Path,
                                                     monkeypatch, capsys) -> None:
    logs, _, _ = _campaign(small_dataset, tmp_path)
    assert main(["train", str(logs), "--out", str(tmp_path / "full"), *_TRAIN]) == 0
    interrupt_training_at(monkeypatch, 45)
    cut = tmp_path / "cut"
    assert main(["train", str(logs), "--out", str(cut), *_TRAIN]) == 130
    monkeypatch.undo()
    assert main(["train", "--resume", str(cut)]) == 0
    for name in ("model.pt", "guide.pt"):
        assert (cut / name).read_bytes() == (tmp_path / "full" / name).read_bytes()
    # a checkpoint whose logs changed is refused naming them, and kept
    interrupt_training_at(monkeypatch, 45)
    again = tmp_path / "again"
    assert main(["train", str(logs), "--out", str(again), *_TRAIN]) == 130
    monkeypatch.undo()
    pd.read_csv(logs / "run4.csv").iloc[:-1].to_csv(logs / "run4.csv", index=False)
    capsys.readouterr()
    before = tree_state(tmp_path)
    assert main(["train", "--resume", str(again)]) == 2
    (err,) = capsys.readouterr().err.strip().splitlines()
    assert re.search(r"logs: the campaign's logs changed since the run was trained \(run4\.csv "
                     r"changed\); restore them, or train again$", err), err
    assert tree_state(tmp_path) == before


def _wide_campaign(small_dataset: Path, root: Path) -> tuple[Path, Path, pd.DataFrame]:
    """Every 10th instant of the small dataset's training runs, a log per run twice: a row
    per wheel (``long/run3.csv``) and a column per wheel (``wide/run3.csv``: Fz_FL, ...)."""
    train = pd.read_parquet(small_dataset / "train.parquet")
    train = train[train.groupby("run_id")["t"].rank(method="dense").astype(int) % 10 == 1]
    quantities = ["kappa", "alpha", "Fz", "Fx", "Fy", "mu"]
    (root / "long").mkdir()
    (root / "wide").mkdir()
    for rid, rows in train.groupby("run_id", sort=True):
        rows = rows[["t", "maneuver", "wheel", *quantities]]
        rows.to_csv(root / "long" / f"run{rid}.csv", index=False)
        wide = rows.pivot(index=["t", "maneuver"], columns="wheel", values=quantities)
        wide.columns = [f"{q}_{w}" for q, w in wide.columns]
        wide.reset_index().to_csv(root / "wide" / f"run{rid}.csv", index=False)
    return root / "long", root / "wide", train


def test_a_campaign_of_logs_with_a_column_per_wheel_trains_as_its_rows_per_wheel_do(
        small_dataset: Path, tmp_path: Path, capsys) -> None:
    long, wide, train = _wide_campaign(small_dataset, tmp_path)
    capsys.readouterr()
    before = tree_state(tmp_path)
    assert main(["train", str(wide), "--out", str(tmp_path / "w"), *_TRAIN]) == 2
    (err,) = capsys.readouterr().err.strip().splitlines()
    assert re.search(r"run0\.csv: has a column per wheel \(kappa_FL, kappa_FR, kappa_RL, "
                     r"kappa_RR\); read it so with --wheel-columns '\{name\}_\{wheel\}'", err), err
    assert tree_state(tmp_path) == before
    assert main(["train", str(wide), "--out", str(tmp_path / "w"), *_TRAIN,
                 "--wheel-columns", "{name}_{wheel}"]) == 0
    assert main(["train", str(long), "--out", str(tmp_path / "l"), *_TRAIN]) == 0
    for name in ("model.pt", "guide.pt"):
        assert (tmp_path / "w" / name).read_bytes() == (tmp_path / "l" / name).read_bytes()
    run = load_run(tmp_path / "w")
    assert run.config["data"]["wheel_columns"] == {"pattern": "{name}_{wheel}",
                                                   "wheels": ["FL", "FR", "RL", "RR"]}
    assert run_training_rows(run).of(train).all()  # read a row per wheel again
    fused = tmp_path / "fusion.json"  # its sequences a run's wheels
    assert main(["fusion-fit", str(tmp_path / "w"), "--out", str(fused), *FUSION_GRID,
                 "--quiet"]) == 0
    assert json.loads(fused.read_text())["rows"] > 0


@pytest.mark.parametrize("files, message", [
    ({}, r"logs: no train\.parquet or train\.csv in this directory, nor logs of a campaign "
         r"\(\.parquet or \.csv files\)$"),
    ({"a.xlsx": b"PK"}, r"nor logs of a campaign \(\.parquet or \.csv files\) \(it holds 1 "
                        r"file\(s\) of other formats, a\.xlsx: a spreadsheet workbook; save the "
                        r"sheet as CSV\)$"),
    ({"a.csv": b"kappa,alpha,Fz,Fx,Fy,mu\n0,0,4000,0,0,0.5\n", "a.csv.gz": None},
     r"two logs are run 'a' \(a\.csv and a\.csv\.gz\); rename one"),
    ({"a.csv": b"kappa,alpha,Fz,Fx,mu\n0,0,4000,0,0.5\n"}, r"a\.csv: .*Fy")])
def test_a_campaign_the_training_cannot_read_is_refused_in_one_line(
        tmp_path: Path, capsys, files: dict, message: str) -> None:
    import gzip

    logs = tmp_path / "logs"
    logs.mkdir()
    for name, raw in files.items():
        (logs / name).write_bytes(gzip.compress(files["a.csv"], mtime=0) if raw is None else raw)
    before = tree_state(tmp_path)
    assert main(["train", str(logs), "--out", str(tmp_path / "run"), "--steps", "5"]) == 2
    (err,) = capsys.readouterr().err.strip().splitlines()
    assert err.startswith("error: ") and re.search(message, err), err
    assert tree_state(tmp_path) == before
