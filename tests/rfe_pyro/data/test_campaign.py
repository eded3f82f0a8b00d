"""A campaign's folder of logs read as one training table, each log a run, and recorded so
that a log added, changed or gone is named."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from rfe_pyro.data.campaign import (
    campaign_changes,
    campaign_record,
    folder_logs,
    load_training,
    read_campaign,
)
from rfe_pyro.data.io import log_stem
from rfe_pyro.data.provenance import record_data, resolve_data
from rfe_pyro.data.validation import DataError

_REQUIRE = ("kappa", "alpha", "Fz", "Fx", "Fy", "mu")


def _log(rows: int = 6, seed: int = 0, **extra) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    return pd.DataFrame({"kappa": rng.normal(0, 0.01, rows), "alpha": rng.normal(0, 0.02, rows),
                         "Fz": rng.uniform(3000, 5000, rows), "Fx": rng.normal(0, 500, rows),
                         "Fy": rng.normal(0, 500, rows), "mu": rng.uniform(0.1, 1.0, rows),
                         **extra})


@pytest.mark.parametrize("name, run", [("wet-2.csv", "wet-2"), ("wet-2.csv.gz", "wet-2"),
                                       ("2026-05-01.run3.parquet", "2026-05-01.run3"),
                                       ("dry.TXT", "dry"), ("ice.CSV.BZ2", "ice")])
def test_a_log_is_the_run_its_name_says(name: str, run: str) -> None:
    assert log_stem(name) == run  # what read_campaign names a log's rows


def test_each_log_is_a_run_and_a_log_with_its_own_runs_keeps_them(tmp_path: Path) -> None:
    _log(4, 0, t=np.arange(4.0)).to_csv(tmp_path / "dry.csv", index=False)
    _log(5, 1).to_csv(tmp_path / "wet.csv.gz", index=False)
    _log(6, 2, run_id=[7, 7, 7, 8, 8, 8]).to_parquet(tmp_path / "snow.parquet")
    (tmp_path / "notes.txt.md").write_text("not a log")
    (tmp_path / "sub").mkdir()
    _log(3, 3).to_csv(tmp_path / "sub" / "inner.csv", index=False)  # not its subfolders'
    df = read_campaign(tmp_path, None, _REQUIRE)
    assert df["run_id"].tolist() == ["dry"] * 4 + ["snow:7"] * 3 + ["snow:8"] * 3 + ["wet"] * 5
    assert "t" not in df.columns  # a column only some logs have is left out
    assert list(df.columns[:6]) == list(_REQUIRE)
    assert load_training(tmp_path, None, _REQUIRE).equals(df)


def test_a_row_without_mu_is_an_unlabelled_row_of_its_log(tmp_path: Path) -> None:
    log = _log(6)
    log.loc[[1, 4], "mu"] = np.nan
    log.to_csv(tmp_path / "a.csv", index=False)
    _log(3, 1).to_csv(tmp_path / "b.csv", index=False)
    df = read_campaign(tmp_path, None, _REQUIRE)
    assert df["mu"].isna().tolist() == [False, True, False, False, True, False] + [False] * 3


def test_a_campaign_is_refused_naming_the_log_or_what_the_folder_holds(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="holds no .parquet or .csv log$"):
        read_campaign(tmp_path, None, _REQUIRE)
    (tmp_path / "a.mf4").write_bytes(b"MDF")
    with pytest.raises(DataError, match=r"log \(it holds 1 file\(s\) of other formats, a\.mf4: "
                                        "an ASAM MDF"):
        read_campaign(tmp_path, None, _REQUIRE)
    _log().to_csv(tmp_path / "a.csv", index=False)
    _log().to_csv(tmp_path / "a.csv.gz", index=False)
    with pytest.raises(DataError, match=r"two logs are run 'a' \(a\.csv and a\.csv\.gz\); "
                                        "rename one"):
        read_campaign(tmp_path, None, _REQUIRE)
    (tmp_path / "a.csv.gz").unlink()
    _log().drop(columns="Fy").to_csv(tmp_path / "b.csv", index=False)
    with pytest.raises(DataError, match=r"b\.csv: .*Fy"):
        read_campaign(tmp_path, None, _REQUIRE)


def test_a_run_records_its_logs_and_names_the_ones_added_changed_or_gone(tmp_path: Path
                                                                         ) -> None:
    logs, run = tmp_path / "logs", tmp_path / "run"
    logs.mkdir()
    for i, name in enumerate(("dry.csv", "ice.csv", "wet.csv")):
        _log(4, i).to_csv(logs / name, index=False)
    rec = record_data(logs, run)
    entry = rec["files"]["train"]
    assert entry["path"] == str(logs.absolute()) and set(entry["logs"]) == {
        "dry.csv", "ice.csv", "wet.csv"}
    assert entry == {**entry, **campaign_record(logs)} and "test" not in rec["files"]
    assert resolve_data(rec, run, "train") == logs
    assert campaign_changes(entry["logs"], logs) == []
    _log(4, 9).to_csv(logs / "wet.csv", index=False)
    _log(4, 5).to_csv(logs / "snow.csv", index=False)
    (logs / "ice.csv").unlink()
    assert campaign_changes(entry["logs"], logs) == ["wet.csv changed", "snow.csv added",
                                                     "ice.csv gone"]
    with pytest.raises(DataError, match=r"logs: the campaign's logs changed since the run was "
                                        r"trained \(wet\.csv changed, snow\.csv added, ice\.csv "
                                        r"gone\); restore them, or train again$"):
        resolve_data(rec, run, "train")
    assert folder_logs(logs) == [logs / "dry.csv", logs / "snow.csv", logs / "wet.csv"]


def test_a_campaign_moved_with_its_run_is_found_beside_it(tmp_path: Path) -> None:
    logs, run = tmp_path / "a" / "logs", tmp_path / "a" / "run"
    logs.mkdir(parents=True)
    run.mkdir()
    _log().to_csv(logs / "dry.csv", index=False)
    rec = record_data(logs, run)
    (tmp_path / "a").rename(tmp_path / "b")
    found = resolve_data(rec, tmp_path / "b" / "run", "train")
    assert found.resolve() == (tmp_path / "b" / "logs").resolve()
    (tmp_path / "b" / "logs" / "dry.csv").unlink()
    (tmp_path / "b" / "logs").rmdir()
    with pytest.raises(DataError, match="the run's campaign of logs is gone"):
        resolve_data(rec, tmp_path / "b" / "run", "train")
