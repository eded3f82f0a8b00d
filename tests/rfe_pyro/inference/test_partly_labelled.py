"""Training tables with rows without ``mu``: unlabelled rows, the runs held out those with
labels, and the commands that read a run's training file again."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from rfe_pyro import load_run
from rfe_pyro.cli import main
from rfe_pyro.data.tensors import TireData, held_out_runs, run_codes
from rfe_pyro.inference.batches import label_rows
from rfe_pyro.inference.fusion_fit import validation_log
from tests.helpers import FUSION_GRID, tree_state


def _runs(n_runs: int = 10, rows: int = 20, unlabelled: tuple[int, ...] = ()) -> pd.DataFrame:
    """A table of ``n_runs`` runs named ``r0``, ``r1``, ...; ``unlabelled`` runs without mu."""
    rng = np.random.default_rng(0)
    run = np.repeat(np.arange(n_runs), rows)
    df = pd.DataFrame({"run_id": [f"r{i}" for i in run], "kappa": rng.normal(0, 0.01, len(run)),
                       "alpha": rng.normal(0, 0.02, len(run)),
                       "Fz": rng.uniform(3000, 5000, len(run)),
                       "Fx": rng.normal(0, 500, len(run)), "Fy": rng.normal(0, 500, len(run)),
                       "mu": rng.uniform(0.1, 1.0, len(run))})
    df.loc[np.isin(run, unlabelled), "mu"] = np.nan
    return df


def _val_runs(df: pd.DataFrame, seed: int, labelled: bool) -> set[str]:
    data = TireData.from_frame(df)
    _, val = data.split_runs(0.3, seed, labelled=labelled)
    names = np.array(sorted(df["run_id"].unique()))  # run_codes: the sorted names' codes
    return set(names[torch.unique(val.run_id).numpy()])


def test_the_runs_held_out_are_runs_with_labels_and_the_same_where_every_run_has_them() -> None:
    gaps = _runs(unlabelled=(0, 2, 4, 6, 8))
    labelled = {f"r{i}" for i in (1, 3, 5, 7, 9)}
    drawn_unlabelled = False
    for seed in range(20):
        assert _val_runs(gaps, seed, labelled=True) <= labelled
        drawn_unlabelled |= not _val_runs(gaps, seed, labelled=False) <= labelled
        full = _runs()
        assert _val_runs(full, seed, labelled=True) == _val_runs(full, seed, labelled=False)
    assert drawn_unlabelled  # the rule is what keeps them out


def test_too_few_runs_with_labels_is_refused_and_two_are_enough() -> None:
    run_id = torch.arange(10).repeat_interleave(5)
    mu = torch.full((50,), float("nan"))
    mu[run_id == 3] = 0.5
    with pytest.raises(ValueError, match=r"friction labels \(mu\) on 1 of 10 runs: training "
                                         "needs them on at least two"):
        held_out_runs(run_id, 0.15, 0, mu)
    mu[run_id == 7] = 0.8
    assert held_out_runs(run_id, 0.15, 0, mu).tolist() in ([3], [7])
    assert len(held_out_runs(run_id, 0.15, 0)) == 2  # without labels: of every run


def test_a_row_without_mu_stays_unlabelled_at_any_labelled_fraction() -> None:
    mu = torch.tensor([0.3, float("nan"), 0.9, float("nan")] * 50)
    assert torch.equal(torch.isnan(label_rows(mu, 1.0, 0)), torch.isnan(mu))
    half = label_rows(mu, 0.5, 0)
    assert not torch.isfinite(half[torch.isnan(mu)]).any()
    assert 0 < int(torch.isfinite(half).sum()) < int(torch.isfinite(mu).sum())


def test_the_fusion_fit_takes_the_runs_the_fit_held_out() -> None:
    df = _runs(unlabelled=(0, 2, 4, 6, 8))
    codes = run_codes(df["run_id"])
    for seed in range(10):
        cfg = {"val_fraction": 0.3, "seed": seed, "labelled_fraction": 0.5}
        got = set(validation_log(df, cfg)["run_id"])
        assert got == _val_runs(df, seed, labelled=True)
        assert validation_log(df, cfg)["mu"].notna().all()
        # a fit without labels drew from every run, and so does its fusion fit
        unsup = set(validation_log(df, {**cfg, "labelled_fraction": 0.0})["run_id"])
        assert unsup == _val_runs(df, seed, labelled=False)
    assert len(np.unique(codes)) == 10


def _dataset(small_dataset: Path, folder: Path, unlabelled: list[int]) -> Path:
    """The small dataset's test split and meta, its training rows thinned and written as a
    CSV (a logger's empty fields where mu is missing) with ``unlabelled`` runs without mu."""
    folder.mkdir()
    for name in ("test.parquet", "meta.json", "tire_front.tir"):
        shutil.copy2(small_dataset / name, folder / name)
    train = pd.read_parquet(small_dataset / "train.parquet").iloc[::10]
    train.loc[train["run_id"].isin(unlabelled), "mu"] = np.nan
    train.to_csv(folder / "train.csv", index=False)
    return folder


def test_rfe_train_reads_rows_without_mu_as_unlabelled(small_dataset: Path, tmp_path: Path,
                                                       capsys) -> None:
    from rfe_pyro.inference.workflow import run_training_rows

    data = _dataset(small_dataset, tmp_path / "data", unlabelled=[0, 2, 4, 6, 8])
    train = pd.read_csv(data / "train.csv")
    without = int(train["mu"].isna().sum())
    assert 0 < without < len(train)
    run = tmp_path / "run"
    assert main(["train", str(data), "--out", str(run), "--recipe", "paper", "--steps", "20",
                 "--no-baseline", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert f"on {len(train):,} rows ({without:,} without mu: unlabelled): " in out
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["data"]["rows"] == len(train) and cfg["data"]["rows_without_mu"] == without
    # what reads the training file again reads its gaps too
    assert run_training_rows(load_run(run)) is not None
    assert main(["evaluate", str(run), "--max-rows", "100000", "--no-oracle", "--quiet"]) == 0
    m = json.loads((run / "eval" / "metrics.json").read_text())
    assert m["train"]["rows"] == len(train) - without  # the training rows with mu are scored
    assert m["test"]["rows"] == len(pd.read_parquet(data / "test.parquet"))
    # the fusion is fitted on the runs the fit held out: runs with labels
    fused = tmp_path / "fusion.json"
    assert main(["fusion-fit", str(run), "--out", str(fused), *FUSION_GRID, "--quiet"]) == 0
    assert "the run's validation runs of" in capsys.readouterr().out and fused.is_file()


def test_a_fusion_fit_scores_the_rows_with_mu_and_refuses_a_log_without_any(
        small_dataset: Path, tmp_path: Path, capsys) -> None:
    data = _dataset(small_dataset, tmp_path / "data", unlabelled=[])
    train = pd.read_csv(data / "train.csv")
    train.loc[train.index % 3 == 0, "mu"] = np.nan  # friction measured on stretches only
    train.to_csv(data / "train.csv", index=False)
    run = tmp_path / "run"
    assert main(["train", str(data), "--out", str(run), "--recipe", "paper", "--steps", "20",
                 "--no-baseline", "--quiet"]) == 0
    capsys.readouterr()
    fused = tmp_path / "fusion.json"
    assert main(["fusion-fit", str(run), "--out", str(fused), *FUSION_GRID, "--quiet"]) == 0
    note = capsys.readouterr().err.strip().splitlines()[0]  # (a few rows' notes follow)
    found = re.search(r"^note: ([\d,]+) of ([\d,]+) rows of the run's validation runs of "
                      r".*train\.csv have no mu: filtered \(their evidence carried on\), "
                      r"not scored$", note)
    assert found, note
    gaps, rows = (int(g.replace(",", "")) for g in found.groups())
    fit = json.loads(fused.read_text())
    assert 0 < gaps < rows and fit["rows"] == rows - gaps
    # a log with no mu at all has nothing to score: one line, nothing written
    log = tmp_path / "nomu.csv"
    pd.read_parquet(data / "test.parquet").assign(mu=np.nan).to_csv(log, index=False)
    again = tmp_path / "fusion2.json"
    assert main(["fusion-fit", str(run), "--data", str(log), "--out", str(again),
                 *FUSION_GRID, "--quiet"]) == 2
    (err,) = capsys.readouterr().err.strip().splitlines()
    assert re.search(r"^error: .*nomu\.csv: no row has mu; fitting the fusion scores the "
                     r"fused estimate against the true mu \(give logs with mu\)$", err), err
    assert not again.exists()


@pytest.mark.parametrize("unlabelled, message", [
    (list(range(10)), "no training row has its friction mu"),
    ([r for r in range(10) if r != 3], r"friction labels \(mu\) on 1 of 10 runs")])
def test_rfe_train_refuses_too_few_labels_and_writes_nothing(small_dataset: Path, tmp_path: Path,
                                                             capsys, unlabelled, message) -> None:
    data = _dataset(small_dataset, tmp_path / "data", unlabelled=unlabelled)
    before = tree_state(tmp_path)
    assert main(["train", str(data), "--out", str(tmp_path / "run"), "--steps", "5"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: rfe train: ")
    assert re.search(message, err[0])
    assert tree_state(tmp_path) == before


def test_a_resumed_run_reads_its_rows_without_mu_again(small_dataset: Path, tmp_path: Path,
                                                       monkeypatch, capsys) -> None:
    from tests.helpers import interrupt_training_at

    data = _dataset(small_dataset, tmp_path / "data", unlabelled=[1, 5])
    argv = ["train", "--recipe", "paper", str(data), "--steps", "60", "--checkpoint-every",
            "20", "--no-baseline", "--quiet", "--seed", "3"]
    assert main([*argv, "--out", str(tmp_path / "full")]) == 0
    interrupt_training_at(monkeypatch, 45)
    out = tmp_path / "cut"
    assert main([*argv, "--out", str(out)]) == 130
    monkeypatch.undo()
    capsys.readouterr()
    assert main(["train", "--resume", str(out)]) == 0
    for name in ("model.pt", "guide.pt"):
        assert (out / name).read_bytes() == (tmp_path / "full" / name).read_bytes()
