"""The test rows' reference posteriors computed once: reused only for the rows and settings
they were computed on, kept in a file that is never replaced, with the same scores."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from rfe_pyro.cli import main
from rfe_pyro.data.validation import DataError
from rfe_pyro.evaluation.evaluate import TAUS, EvalConfig, evaluate
from rfe_pyro.evaluation.references import (
    load_references,
    references_key,
    save_references,
)
from rfe_pyro.evaluation.workflow import dataset_references, true_tire
from rfe_pyro.inference.workflow import load_run


@pytest.fixture(scope="module")
def scored(small_run: Path, small_dataset: Path):
    """The run, a function evaluating it on the dataset's test rows, and one evaluation."""
    run = load_run(small_run)
    meta = json.loads((small_dataset / "meta.json").read_text())
    test = pd.read_parquet(small_dataset / "test.parquet")
    tire, _ = true_tire(meta, small_dataset, small_run)
    observe = tuple(run.config["model"]["observe"])

    def ev(rows: int = 300, references=None, table: pd.DataFrame = test):
        return evaluate(run.model, run.guide, run.baseline, {"test": table}, observe, tire,
                        meta["noise"], meta.get("mu_mode", "discrete"),
                        EvalConfig(max_rows=rows, progress=False), references)

    return ev, ev(), test, (observe, tire, meta)


def test_references_are_reused_for_their_rows_alone(scored) -> None:
    ev, first, test, _ = scored
    again = ev(references=first.references)
    assert again.references is first.references and again.metrics == first.metrics
    # the check can fail: other rows (a smaller subset) get their own, computed anew
    other = ev(rows=200, references=first.references)
    assert other.references is not first.references
    assert other.references.key != first.references.key
    assert other.metrics == ev(rows=200).metrics  # as if none had been given
    assert first.metrics["config"]["references_key"] == first.references.key


def test_the_key_covers_every_input_of_the_references(scored) -> None:
    _, first, _, (observe, tire, meta) = scored
    table = first.rows["test"]
    args = dict(grid_size=201, nodes=(5, 5, 3), taus=TAUS)
    key = references_key(table, observe, tire, meta["noise"], meta["mu_mode"], **args)
    assert key == first.references.key
    moved = table.copy()
    moved.loc[0, observe[0]] += 1.0  # one force of one row, by 1 N
    noisier = {**meta["noise"], "force_std": meta["noise"]["force_std"] * 2}
    other_tire = tire.with_values(PDX1=tire["PDX1"] * 1.001)
    for changed in (references_key(moved, observe, tire, meta["noise"], meta["mu_mode"], **args),
                    references_key(table, observe, tire, noisier, meta["mu_mode"], **args),
                    references_key(table, observe, other_tire, meta["noise"], meta["mu_mode"],
                                   **args),
                    references_key(table, observe, tire, meta["noise"], meta["mu_mode"],
                                   **{**args, "nodes": (3, 3, 3)})):
        assert changed != key


def test_a_references_file_round_trips_and_is_never_replaced(scored, tmp_path: Path) -> None:
    _, first, _, _ = scored
    path = tmp_path / "refs.npz"
    assert save_references(first.references, path)
    raw = path.read_bytes()
    assert not save_references(scored[0](rows=200).references, path)  # there already: kept
    assert path.read_bytes() == raw and sorted(os.listdir(tmp_path)) == ["refs.npz"]
    mask = os.umask(0)
    os.umask(mask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~mask  # an ordinary file's mode
    back = load_references(path)
    assert back.key == first.references.key and back.rows == first.references.rows
    for name, fields in first.references.read_outs.items():
        for field, values in fields.items():
            assert np.array_equal(back.read_outs[name][field], values), (name, field)


def test_a_file_of_another_kind_is_refused_by_name(tmp_path: Path) -> None:
    text, other, one = tmp_path / "notes.npz", tmp_path / "other.npz", tmp_path / "one.npy"
    text.write_text("not an archive\n")
    np.savez(other, x=np.zeros(3))
    np.save(one, np.zeros(3))
    for path in (text, other, one):
        with pytest.raises(DataError, match=f"{path}: not a references file"):
            load_references(path)


def test_rfe_evaluate_keeps_and_reuses_its_references(small_run: Path, small_dataset: Path,
                                                      tmp_path: Path, capsys) -> None:
    run = Path(shutil.copytree(small_run, tmp_path / small_run.name))
    refs = tmp_path / "new folder" / "refs.npz"  # its folder made, as for every output
    base = ["evaluate", str(run), "--data", str(small_dataset), "--quiet",
            "--references", str(refs)]
    assert main([*base, "--max-rows", "300", "--out", str(tmp_path / "e1")]) == 0
    assert "wrote the references to" in capsys.readouterr().out and refs.is_file()
    raw = refs.read_bytes()
    assert main([*base, "--max-rows", "300", "--out", str(tmp_path / "e2")]) == 0
    assert "reused the references in" in capsys.readouterr().out
    assert ((tmp_path / "e1" / "metrics.json").read_bytes()
            == (tmp_path / "e2" / "metrics.json").read_bytes())
    # other rows: their references computed anew, the file left as it was
    assert main([*base, "--max-rows", "200", "--out", str(tmp_path / "e3")]) == 0
    assert "holds the references of other rows or settings" in capsys.readouterr().out
    assert refs.read_bytes() == raw


@pytest.mark.parametrize("what", ["a folder", "a text file"])
def test_rfe_evaluate_refuses_a_references_path_it_cannot_use(small_run: Path,
                                                              small_dataset: Path,
                                                              tmp_path: Path, capsys,
                                                              what: str) -> None:
    run = Path(shutil.copytree(small_run, tmp_path / small_run.name))
    path = tmp_path / "refs"
    if what == "a folder":
        path.mkdir()
    else:
        path.write_text("mine\n")
    rc = main(["evaluate", str(run), "--data", str(small_dataset), "--quiet", "--max-rows",
               "200", "--out", str(tmp_path / "e"), "--references", str(path)])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and str(path) in err, err
    assert not (tmp_path / "e").exists()  # refused before any work
    assert what == "a folder" or path.read_text() == "mine\n"


def test_references_that_cannot_be_kept_leave_the_evaluation(small_run: Path,
                                                             small_dataset: Path,
                                                             tmp_path: Path, capsys,
                                                             monkeypatch) -> None:
    import rfe_pyro.evaluation.references as R

    def full(refs, path):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(R, "save_references", full)
    run = Path(shutil.copytree(small_run, tmp_path / small_run.name))
    rc = main(["evaluate", str(run), "--data", str(small_dataset), "--quiet", "--max-rows",
               "200", "--out", str(tmp_path / "e"), "--references", str(tmp_path / "r.npz")])
    err = capsys.readouterr().err
    assert rc == 0 and (tmp_path / "e" / "metrics.json").is_file()  # the evaluation stands
    assert err == (f"warning: the references were not kept in {tmp_path / 'r.npz'} "
                   "(No space left on device)\n")


def test_a_datasets_references_are_those_its_runs_are_scored_against(scored,
                                                                     small_dataset: Path
                                                                     ) -> None:
    # from the data alone, before any run: the rows and settings rfe evaluate scores
    ev, first, _, (observe, _, _) = scored
    refs = dataset_references(small_dataset, observe, EvalConfig(max_rows=300, progress=False))
    assert refs.key == first.references.key
    again = ev(references=refs)
    assert again.references is refs and again.metrics == first.metrics
    with pytest.raises(DataError, match="no simulator meta.json"):
        dataset_references(small_dataset / "nowhere", observe)


def test_the_demo_computes_the_references_beside_its_training(scored, small_dataset: Path,
                                                              tmp_path: Path, capsys) -> None:
    from rfe_pyro.cli.demo import _references_beside

    _, first, _, _ = scored
    # at the priority of the tests beside it: at the lowest, it would wait for all of them
    with _references_beside(small_dataset, 300, True, nice=0) as ready:
        path = ready()
        assert path is not None and load_references(path).key == first.references.key
    assert not path.parent.exists()  # its temporary folder goes with the block
    with _references_beside(small_dataset, 300, False) as ready:  # no free core: none
        assert ready() is None
    # a worker that fails says so in one line, and the evaluation computes them
    with _references_beside(tmp_path / "no data", 300, True, nice=0) as ready:
        assert ready() is None
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "the evaluation computes them" in err, err
