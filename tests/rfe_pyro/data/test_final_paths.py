"""Records written inside an output under construction name the place that will exist:
`rfe demo` builds its data and run in one hidden folder, and the run's config.json and the
evaluation's metrics.json named that folder, gone once the demo was renamed into place."""

from __future__ import annotations

import json
from pathlib import Path

import pytest


def test_a_path_inside_nested_builds_maps_to_where_it_will_be(tmp_path: Path) -> None:
    from rfe_pyro.data.outputs import building, final_path

    outside = tmp_path / "elsewhere" / "train.parquet"
    assert final_path(outside) == outside  # nothing being built: as it is
    with building(tmp_path / "demo", "demo", command="test") as demo_tmp:
        data = demo_tmp / "data" / "train.parquet"
        assert final_path(data) == tmp_path / "demo" / "data" / "train.parquet"
        assert final_path(outside) == outside
        with building(demo_tmp / "run", "run", command="test") as run_tmp:
            assert final_path(run_tmp / "eval") == tmp_path / "demo" / "run" / "eval"
            assert final_path(data) == tmp_path / "demo" / "data" / "train.parquet"
        # that build is over: only the demo's maps it now
        assert final_path(run_tmp / "eval") == tmp_path / "demo" / run_tmp.name / "eval"
    assert final_path(data) == data


def test_a_failed_build_leaves_no_mapping(tmp_path: Path) -> None:
    from rfe_pyro.data.outputs import building, final_path

    with pytest.raises(RuntimeError), building(tmp_path / "d", "demo", command="test") as tmp:
        raise RuntimeError("the command failed")
    assert final_path(tmp / "x") == tmp / "x"


def test_the_run_records_its_data_where_it_will_be_and_still_finds_it(tmp_path: Path) -> None:
    from rfe_pyro.data.outputs import building
    from rfe_pyro.data.provenance import record_data, resolve_data

    with building(tmp_path / "demo", "demo", command="test") as tmp:
        (tmp / "data").mkdir()
        (tmp / "data" / "train.parquet").write_bytes(b"rows")
        (tmp / "data" / "meta.json").write_text(json.dumps({"mu_mode": "discrete"}))
        (tmp / "run").mkdir()
        rec = record_data(tmp / "data" / "train.parquet", tmp / "run")
        final = tmp_path / "demo" / "data"
        assert rec["dir"] == str(final)
        assert rec["files"]["train"]["path"] == str(final / "train.parquet")
        assert rec["files"]["meta"]["relative"] == "../data/meta.json"
        # while the demo is built, the run finds its data by the relative path
        assert resolve_data(rec, tmp / "run", "train") == tmp / "run" / "../data/train.parquet"
    # and afterwards by the recorded one
    assert resolve_data(rec, tmp_path / "demo" / "run", "train") == final / "train.parquet"
