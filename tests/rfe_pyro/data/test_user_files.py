"""Files a user put inside an rfe output, or a file an output lists, are never lost to a
command: replacing an output folder (``--force``) takes it whole, so a file no rfe command
wrote there is refused by name before any work; a file target that an output's manifest lists
(a run's history.json given to ``rfe estimate --summary``) is refused, ``--force`` or not,
since writing it breaks that output (found at stop 56: the run no longer loaded)."""

from __future__ import annotations

from pathlib import Path

import pytest


def _run(folder: Path) -> Path:
    from rfe_pyro.data.outputs import building

    with building(folder, "run", command="test") as tmp:
        (tmp / "history.json").write_text("{}")
        with building(tmp / "eval", "evaluation", command="test") as ev:
            (ev / "report.md").write_text("# report")
    return folder


def test_an_output_with_only_its_own_files_is_replaced(tmp_path: Path) -> None:
    from rfe_pyro.data.outputs import building, stray_files

    run = _run(tmp_path / "run")
    (run / ".eval.lock").write_text("a lock a stopped command left")  # rfe's own
    assert stray_files(run) == []
    with building(run, "run", force=True, command="test") as tmp:
        (tmp / "history.json").write_text('{"new": 1}')
    assert (run / "history.json").read_text() == '{"new": 1}' and not (run / "eval").exists()


@pytest.mark.parametrize("where", ["notes.txt", "eval/est.csv", "eval/sub/x.csv"])
def test_a_user_file_inside_blocks_the_replacement_and_stays(tmp_path: Path,
                                                             where: str) -> None:
    from rfe_pyro.data.outputs import OutputError, building, stray_files

    run = _run(tmp_path / "run")
    mine = run / where
    mine.parent.mkdir(parents=True, exist_ok=True)
    mine.write_text("mine")
    assert stray_files(run) == [where]
    with pytest.raises(OutputError, match="no rfe command wrote") as err:
        with building(run, "run", force=True, command="test"):
            raise AssertionError("the build must not start")
    assert where in str(err.value) and mine.read_text() == "mine"
    assert (run / "history.json").read_text() == "{}"


def test_a_file_an_output_lists_is_named_with_its_output(tmp_path: Path) -> None:
    from rfe_pyro.data.outputs import listing_output

    run = _run(tmp_path / "run")
    assert listing_output(run / "history.json") == (run, "run")
    assert listing_output(run / "manifest.json") == (run, "run")
    assert listing_output(run / "eval" / "report.md") == (run / "eval", "evaluation")
    assert listing_output(run / "summary.json") is None  # not listed: writing breaks nothing
    assert listing_output(tmp_path / "elsewhere.json") is None
