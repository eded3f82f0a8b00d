"""The CLI as a tool people trust with their files: a table of bad invocations (exit code,
one-line message, nothing written or changed), output folders that are never destroyed,
the lock, diverged fits, interrupts, and data provenance."""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from rfe_pyro import load_run
from rfe_pyro.cli import main
from rfe_pyro.data.outputs import lock
from tests.helpers import resign, tree_state


@pytest.fixture
def ws(tmp_path: Path, small_dataset: Path, small_run: Path, monkeypatch) -> Path:
    """A workspace: copies of the session's dataset (d) and run (r), trained on d, and a
    user's folder (u) with files of their own; the working directory is the workspace."""
    shutil.copytree(small_dataset, tmp_path / "d")
    shutil.copytree(small_run, tmp_path / "r")
    cfg = json.loads((tmp_path / "r" / "config.json").read_text())
    for role in cfg["data"]["files"]:  # point the run copy at the data copy
        name = Path(cfg["data"]["files"][role]["path"]).name
        cfg["data"]["files"][role]["path"] = str(tmp_path / "d" / name)
        cfg["data"]["files"][role]["relative"] = f"../d/{name}"
    (tmp_path / "r" / "config.json").write_text(json.dumps(cfg))
    resign(tmp_path / "r", "config.json")
    (tmp_path / "u").mkdir()
    (tmp_path / "u" / "README.md").write_text("mine\n")
    (tmp_path / "u" / "Makefile").write_text("all:\n")
    monkeypatch.chdir(tmp_path)
    return tmp_path


def _csv(ws: Path, name: str, change: Callable[[pd.DataFrame], pd.DataFrame]) -> str:
    df = pd.read_parquet(ws / "d" / "train.parquet").iloc[::4]
    change(df).to_csv(ws / name, index=False)
    return name


def _scaled(col: str, factor: float) -> Callable[[pd.DataFrame], pd.DataFrame]:
    def f(df: pd.DataFrame) -> pd.DataFrame:
        return df.assign(**{col: df[col] * factor})
    return f


def _tire_csv(ws: Path, name: str, text: str) -> str:
    (ws / name).write_text(text)
    return name


_TIRE_HEAD = "Fz_N,kappa,alpha_rad,gamma_rad,Vx_mps\n"


def _edit_config(ws: Path, edit: Callable[[dict], None]) -> None:
    cfg = json.loads((ws / "r" / "config.json").read_text())
    edit(cfg)
    (ws / "r" / "config.json").write_text(json.dumps(cfg))
    resign(ws / "r", "config.json")


def _edit_manifest(ws: Path, edit: Callable[[dict], object]) -> None:
    mf = ws / "r" / "manifest.json"
    m = json.loads(mf.read_text())
    out = edit(m)
    mf.write_text(json.dumps(m if out is None else out))


def _set(cfg: dict, *keys_value) -> None:
    *keys, last, value = keys_value
    for k in keys:
        cfg = cfg[k]
    cfg[last] = value


@dataclass
class Case:
    name: str
    argv: list[str]
    code: int
    message: str
    setup: Callable[[Path], object] | None = None


# the output rules are the command's whatever it fits: one refit start, in this process (the
# default's two starts side by side cost two processes' start-up, 28 s against 12 s a call)
T = ["train", "d", "--steps", "20", "--quiet", "--no-baseline", "--guide-start", "trained"]
CASES = [
    # output folders that hold other things, or an earlier output, or are files
    Case("train into its own data", ["train", "d", "--out", "d", "--steps", "20"], 2,
         "holds an rfe dataset"),
    Case("train into a user's folder", [*T, "--out", "u"], 2, "not an rfe output"),
    Case("train into the working directory", [*T, "--out", "."], 2, "not an rfe output"),
    Case("train over a run without --force", [*T, "--out", "r"], 2, "pass --force"),
    Case("train --out an existing file", [*T, "--out", "u/README.md"], 2, "existing file"),
    Case("train --out below a file", [*T, "--out", "u/README.md/run"], 2, "is a file"),
    # a width of 1e9 had been built until the kernel's OOM killer ended the command (stop 58)
    Case("train --hidden too wide", [*T, "--out", "new", "--hidden", "1000000000"], 2,
         "the model's hidden sizes (--hidden) must be <= 4,096"),
    Case("train --guide-hidden too wide", [*T, "--out", "new", "--guide-hidden", "5000"], 2,
         "the guide's hidden sizes (--guide-hidden) must be <= 4,096"),
    Case("simulate into a user's folder", ["simulate", "--out", "u", "--scale", "small"], 2,
         "not an rfe output"),
    Case("simulate over a run", ["simulate", "--out", "r", "--scale", "small", "--force"], 2,
         "holds an rfe run"),
    Case("evaluate --out a dataset", ["evaluate", "r", "--out", "d"], 2,
         "holds an rfe dataset"),
    Case("evaluate over an evaluation without --force", ["evaluate", "r", "--out", "e"], 2,
         "pass --force", lambda ws: (ws / "e").mkdir() or (ws / "e" / "manifest.json")
         .write_text('{"kind": "evaluation", "files": {}}')),
    Case("evaluate --out a user's folder", ["evaluate", "r", "--out", "u"], 2,
         "not an rfe output"),
    Case("demo into a user's folder", ["demo", "--out", "u"], 2, "not an rfe output"),
    Case("reference into a user's folder", ["reference", "r", "--out", "u"], 2,
         "not an rfe output"),
    # diverged training
    Case("train --lr 10", [*T, "--out", "new", "--lr", "10", "--steps", "60"], 1,
         "learning rate"),
    Case("train --lr 10, the paper's recipe", [*T, "--out", "new", "--lr", "10", "--steps",
                                               "60", "--recipe", "paper"], 1, "learning rate"),
    # rfe tire
    Case("tire --out a folder", ["tire", "--inputs", "x.csv", "--out", "u"], 2, "is a folder",
         lambda ws: _tire_csv(ws, "x.csv", _TIRE_HEAD + "4000,0,0,0,10\n")),
    Case("tire --plot x.xyz", ["tire", "--plot", "x.xyz"], 2, "unknown image format"),
    Case("tire --out an existing file", ["tire", "--inputs", "x.csv", "--out", "u/README.md"],
         2, "exists; pass --force",
         lambda ws: _tire_csv(ws, "x.csv", _TIRE_HEAD + "4000,0,0,0,10\n")),
    Case("tire --plot an existing file", ["tire", "--plot", "u/Makefile"], 2,
         "exists; pass --force"),
    Case("tire header-only CSV", ["tire", "--inputs", "x.csv", "--out", "o.csv"], 2,
         "only a header", lambda ws: _tire_csv(ws, "x.csv", _TIRE_HEAD)),
    Case("tire row with an extra field", ["tire", "--inputs", "x.csv", "--out", "o.csv"], 2,
         "line 3: 6 fields", lambda ws: _tire_csv(ws, "x.csv", _TIRE_HEAD
                                                  + "4000,0,0,0,10\n4000,0,0,0,10,5\n")),
    Case("tire duplicate column names", ["tire", "--inputs", "x.csv", "--out", "o.csv"], 2,
         "duplicate column", lambda ws: _tire_csv(ws, "x.csv", _TIRE_HEAD.strip()
                                                  + ",kappa\n4000,0,0,0,10,0\n")),
    Case("tire slip angle in degrees", ["tire", "--inputs", "x.csv", "--out", "o.csv"], 2,
         "looks like degrees", lambda ws: _tire_csv(ws, "x.csv", _TIRE_HEAD
                                                    + "4000,0,5,0,10\n")),
    Case("tire loads in kN", ["tire", "--inputs", "x.csv", "--out", "o.csv"], 2, "kN",
         lambda ws: _tire_csv(ws, "x.csv", _TIRE_HEAD + "4,0,0.01,0,10\n")),
    Case("tire file with a duplicate key", ["tire", "dup.tir", "--plot", "p.png"], 2,
         "duplicate key", lambda ws: (ws / "dup.tir").write_text(
             (ws / "d" / "tire_front.tir").read_text() + "\nLMUX = 2\n")),
    # data that cannot be right
    Case("--columns onto an existing column", [*T, "--out", "new", "--columns",
                                               "kappa=kappa_true"], 2, "two columns named"),
    Case("slip ratio in percent", ["train", "pct.csv", "--out", "new", "--steps", "20"], 2,
         "looks like percent", lambda ws: _csv(ws, "pct.csv", _scaled("kappa", 100))),
    Case("slip angle in degrees", ["train", "deg.csv", "--out", "new", "--steps", "20"], 2,
         "looks like degrees", lambda ws: _csv(ws, "deg.csv", _scaled("alpha", 180 / np.pi))),
    # the runs are what validation holds out: under a logger's name they had been missed
    # as "no run_id column" without the mapping (stop 58)
    Case("run ids under another name", ["train", "ids.csv", "--out", "new", "--steps", "20"],
         2, "has no run_id column, but 'RunID' looks like one; map it with --columns "
         "run_id=RunID", lambda ws: _csv(ws, "ids.csv",
                                         lambda df: df.rename(columns={"run_id": "RunID"}))),
    Case("loads in kN", ["train", "kn.csv", "--out", "new", "--steps", "20"], 2, "kN",
         lambda ws: _csv(ws, "kn.csv", _scaled("Fz", 1e-3))),
    # a force in kN beside a load in N: its slip's stiffness is too small, as in percent or
    # degrees, but the fix is the force's (until stop 55 it said to divide the slip by 100)
    Case("longitudinal force in kN", ["train", "fx.csv", "--out", "new", "--steps", "20"], 2,
         "column 'Fx': the tire's normalized slip ratio stiffness",
         lambda ws: _csv(ws, "fx.csv", _scaled("Fx", 1e-3))),
    Case("lateral force in kN", ["train", "fy.csv", "--out", "new", "--steps", "20"], 2,
         "the column looks like kN beside a load in N: multiply it by 1000",
         lambda ws: _csv(ws, "fy.csv", _scaled("Fy", 1e-3))),
    Case("friction 3.5", ["train", "mu.csv", "--out", "new", "--steps", "20"], 2,
         "outside (0, 2]", lambda ws: _csv(ws, "mu.csv", lambda df: df.assign(mu=3.5))),
    Case("label sigma not two numbers", ["train", "d", "--out", "new", "--label-sigma", "0.1"],
         2, "--label-sigma takes HIGH,LOW"),
    Case("label sigma wider at high excitation", ["train", "d", "--out", "new",
                                                  "--label-sigma", "0.3,0.03"], 2,
         "LabelSigma needs"),
    Case("cut without labelled rows", ["train", "d", "--out", "new", "--cut",
                                       "--labelled-fraction", "0"], 2, "cut needs labelled rows"),
    Case("CSV row with an extra field", ["train", "x.csv", "--out", "new"], 2, "fields",
         lambda ws: (ws / "x.csv").write_text(
             "kappa,alpha,Fz,Fx,Fy,mu\n0,0,4000,0,0,0.5\n0,0,4000,0,0,0.5,7\n")),
    Case("CSV duplicate column names", ["train", "x.csv", "--out", "new"], 2,
         "duplicate column", lambda ws: (ws / "x.csv").write_text(
             "kappa,alpha,Fz,Fx,Fy,mu,Fx\n0,0,4000,0,0,0.5,0\n")),
    # data that is not there (until stop 55 an internal error, FileNotFoundError)
    Case("evaluate --data that is not there", ["evaluate", "r", "--data", "nothere.csv",
                                               "--out", "new"], 2,
         "--data nothere.csv: no such file or folder"),
    Case("reference --data that is not there", ["reference", "r", "--data", "nothere",
                                                "--out", "new"], 2,
         "--data nothere: no such file or folder"),
    # runs that cannot be trusted
    Case("evaluate --max-rows 0", ["evaluate", "r", "--max-rows", "0", "--out", "e"], 2,
         "max_rows"),
    Case("unknown decoder in config.json", ["evaluate", "r", "--out", "e"], 2,
         "cannot rebuild", lambda ws: _edit_config(ws, lambda c: _set(c, "model", "decoder",
                                                                       "nope"))),
    Case("manifest omits model.pt", ["evaluate", "r", "--out", "e"], 2,
         "does not list model.pt",
         lambda ws: _edit_manifest(ws, lambda m: m["files"].pop("model.pt") and None)),
    Case("malformed manifest", ["evaluate", "r", "--out", "e"], 2, "malformed manifest",
         lambda ws: _edit_manifest(ws, lambda m: {"kind": "run", "files": [1, 2]})),
    Case("unreadable manifest", ["evaluate", "r", "--out", "e"], 2, "unreadable manifest",
         lambda ws: (ws / "r" / "manifest.json").write_text("{not json")),
    Case("extra weights file", ["evaluate", "r", "--out", "e"], 2, "not in the manifest",
         lambda ws: shutil.copy(ws / "r" / "model.pt", ws / "r" / "model2.pt")),
    Case("changed data file", ["evaluate", "r", "--out", "e"], 2, "changed since",
         lambda ws: (ws / "d" / "test.parquet").write_bytes(
             (ws / "d" / "train.parquet").read_bytes())),
    Case("resume a finished run", ["train", "--resume", "r"], 2,
         "a finished run, nothing to resume"),  # had said to start the training again
    Case("resume without a checkpoint", ["train", "--resume", "u"], 2,
         "no checkpoint to resume"),
    # rfe estimate: outputs and logs
    # a filter setting with --fuse none had been taken and done nothing (stop 58)
    Case("estimate --fuse none with a filter setting", ["estimate", "r", "--data",
         "d/test.parquet", "--out", "u/e.csv", "--fuse", "none", "--drift", "0.1", "--hazard",
         "1"], 2, "--drift --hazard: with --fuse none nothing is fused"),
    Case("estimate onto its own log", ["estimate", "r", "--data", "d/test.parquet", "--out",
                                       "d/test.parquet", "--force"], 2, "is the input log"),
    # a file an output lists, and a user's file inside an output (stop 56: --summary
    # r/history.json --force broke the run; --force replaced a run with a user's file in it)
    Case("estimate --summary onto a run's file",
         ["estimate", "r", "--data", "d/test.parquet", "--out", "new.csv", "--summary",
          "r/history.json", "--force"], 2, "is a file of the rfe run"),
    Case("estimate --summary onto its estimates",
         ["estimate", "r", "--data", "d/test.parquet", "--out", "new.csv", "--summary",
          "new.csv"], 2, "is also where the estimates"),
    Case("export onto a run's weights", ["export", "r", "--out", "r/model.pt", "--force"], 2,
         "is a file of the rfe run"),
    Case("train over a run holding a user's file", [*T, "--out", "r", "--force"], 2,
         "no rfe command wrote there (notes.txt)",
         lambda ws: (ws / "r" / "notes.txt").write_text("mine\n")),
    Case("estimate over a user's file", ["estimate", "r", "--data", "d/test.parquet",
                                         "--out", "u/mine.csv"], 2, "pass --force",
         lambda ws: (ws / "u" / "mine.csv").write_text("a\n1\n")),
    Case("estimate --out a folder", ["estimate", "r", "--data", "d/test.parquet", "--out",
                                     "u.parquet"], 2, "is a folder",
         lambda ws: (ws / "u.parquet").mkdir()),
    Case("estimate --out an unknown format", ["estimate", "r", "--data", "d/test.parquet",
                                              "--out", "est.xlsx"], 2,
         "unknown output format '.xlsx'; use .parquet, .csv, .csv.gz"),
    Case("estimate a missing log", ["estimate", "r", "--data", "nope.csv", "--out",
                                    "est.parquet"], 2, "no such file"),
    Case("estimate a log in degrees", ["estimate", "r", "--data", "deg.csv", "--out",
                                       "est.parquet"], 2, "degrees",
         lambda ws: _csv(ws, "deg.csv", _scaled("alpha", 57.3))),
    Case("estimate a log without Fy", ["estimate", "r", "--data", "nofy.csv", "--out",
                                       "est.csv"], 2, "Fy",
         lambda ws: _csv(ws, "nofy.csv", lambda df: df.drop(columns=["Fy"]))),
    Case("estimate with a bad filter setting", ["estimate", "r", "--data", "d/test.parquet",
                                                "--out", "est.parquet", "--drift", "-1"], 2,
         "drift"),
    Case("estimate --summary over a user's file", ["estimate", "r", "--data", "d/test.parquet",
                                                   "--out", "est.parquet", "--summary",
                                                   "u/README.md"], 2, "pass --force"),
    Case("estimate a log out of time order", ["estimate", "r", "--data", "back.csv", "--out",
                                              "est.parquet"], 2, "go back in time",
         lambda ws: _csv(ws, "back.csv", lambda df: df.iloc[::-1])),
    Case("estimate --plot an unknown format", ["estimate", "r", "--data", "d/test.parquet",
                                               "--out", "est.parquet", "--plot", "p.xyz"], 2,
         "unknown image format"),
]


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_bad_invocation(case: Case, ws: Path, capsys) -> None:
    if case.setup is not None:
        case.setup(ws)
    before = tree_state(ws)
    code = main(case.argv)
    err = capsys.readouterr().err
    assert code == case.code, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and case.message in lines[0], err
    assert "Traceback" not in err
    assert tree_state(ws) == before, "the command wrote or changed files"
    assert not list(ws.glob(".*")), "the command left hidden files behind"


def test_an_evaluation_of_the_training_rows_says_so(ws: Path, capsys) -> None:
    # scored on what the run learned from, the figures are no held-out ones: said in the
    # report and on stderr (stop 56), and not for the dataset's test rows
    args = ["evaluate", "r", "--max-rows", "500", "--no-oracle", "--quiet"]
    assert main([*args, "--data", "d/train.parquet", "--out", "e1"]) == 0
    err = capsys.readouterr().err
    assert "are rows the run was trained on" in err
    assert "are rows the run was trained on" in (ws / "e1" / "report.md").read_text()
    seen = json.loads((ws / "e1" / "metrics.json").read_text())["training_rows_scored"]
    assert seen["rows"] == 500 and seen["share"] == 1.0
    assert main([*args, "--out", "e2"]) == 0
    assert "trained on" not in capsys.readouterr().err
    assert "training_rows_scored" not in json.loads((ws / "e2" / "metrics.json").read_text())


def test_an_evaluation_of_few_runs_says_its_figures_say_little(ws: Path, capsys) -> None:
    # 12 rows of one run had been reported as coverage 100.00 % like any other (stop 57)
    one = pd.read_parquet(ws / "d" / "test.parquet")
    one[one["run_id"] == one["run_id"].iloc[0]].head(12).to_csv(ws / "one.csv", index=False)
    args = ["evaluate", "r", "--no-oracle", "--quiet"]
    assert main([*args, "--data", "one.csv", "--out", "e1"]) == 0  # one friction: no SMSLL
    err = capsys.readouterr().err
    assert "warning: only 12 rows of 1 run were scored" in err
    assert "only 12 rows of 1 run" in (ws / "e1" / "report.md").read_text()
    assert json.loads((ws / "e1" / "metrics.json").read_text())["few_scored"] == {
        "rows": 12, "runs": 1}
    assert main([*args, "--max-rows", "500", "--out", "e2"]) == 0  # the test split's runs
    assert "were scored" not in capsys.readouterr().err
    assert "few_scored" not in json.loads((ws / "e2" / "metrics.json").read_text())
    # run ids under a logger's name are named with their mapping, not dropped unsaid (stop 58)
    one.head(12).rename(columns={"run_id": "RunID"}).to_csv(ws / "ids.csv", index=False)
    assert main([*args, "--data", "ids.csv", "--out", "e3"]) == 0
    assert ("the rows have no run_id column, but 'RunID' looks like one and was not read as "
            "it (the evaluation counts runs by it); map it with --columns run_id=RunID"
            ) in capsys.readouterr().err
    assert main([*args, "--data", "ids.csv", "--out", "e4", "--columns", "run_id=RunID"]) == 0
    assert "looks like one" not in capsys.readouterr().err


@pytest.mark.parametrize(("argv", "says"), [
    (["estimate", "r", "--data", "d", "--out", "o.csv", "--fuse", "x"],
     "argument --fuse: invalid choice: 'x'"),
    (["train", "d", "--steps", "abc"], "argument --steps: invalid int value: 'abc'"),
    (["estimate"], "the following arguments are required: run, --data, --out"),
    (["bogus"], "invalid choice: 'bogus'"),
    (["demo", "--seed", "-1"], "argument --seed: seed -1 is outside 0 .. 2**32 - 1"),
    (["train", "d", "--lr", "nan"], "argument --lr: 'nan' is not a finite number"),
    # an option the command lacks is refused by the top-level parser: the command's help
    # is named, not rfe's (stop 58)
    (["tire", "--quiet"], "unrecognized arguments: --quiet (see rfe tire --help)"),
    (["bogus", "--x"], "invalid choice: 'bogus'"),
])
def test_an_option_argparse_refuses_is_one_line_naming_the_help(ws: Path, capsys, argv,
                                                                 says: str) -> None:
    # argparse printed the command's whole usage before its line (11 lines for rfe
    # estimate), unlike every other refusal (stop 57)
    before = tree_state(ws)
    with pytest.raises(SystemExit) as exc:
        main(argv)
    err = capsys.readouterr().err
    assert exc.value.code == 2 and len(err.strip().splitlines()) == 1, err
    assert says in err and err.rstrip().endswith("--help)")
    assert tree_state(ws) == before


def test_debug_shows_the_traceback(ws: Path) -> None:
    from rfe_pyro.data.outputs import OutputError

    with pytest.raises(OutputError):
        main(["--debug", "train", "d", "--out", "d"])
    with pytest.raises(OutputError):
        main(["train", "d", "--out", "d", "--debug"])


@pytest.mark.parametrize(("argv", "work"), [
    ([*T, "--out", "new"], "rfe_pyro.inference.workflow.train_run"),
    (["evaluate", "r", "--out", "new", "--quiet"], "rfe_pyro.evaluation.workflow.evaluate_run"),
    (["simulate", "--out", "new", "--scale", "small", "--quiet"],
     "rfe_pyro.simulation.dataset.simulate_dataset"),
], ids=["train", "evaluate", "simulate"])
def test_second_writer_fails_at_once(ws: Path, capsys, monkeypatch, argv: list[str],
                                     work: str) -> None:
    # at once: before the command's work, not when its output is written after it
    def work_started(*args, **kwargs):
        raise AssertionError(f"{work} ran while another process was writing the output")

    monkeypatch.setattr(work, work_started)
    with lock(ws / "new", "rfe train (test)"):
        assert main(argv) == 2
    err = capsys.readouterr().err
    assert "rfe train (test) (pid" in err and "is writing it now" in err
    assert len(err.strip().splitlines()) == 1 and not (ws / "new").exists()
    # and once the writer is done, its lock file (removed) stops nothing
    assert not (ws / ".new.lock").exists()


@pytest.mark.parametrize("error, code, said", [
    (RuntimeError("[enforce fail at alloc_cpu.cpp:127] err == 0. DefaultCPUAllocator: can't "
                  "allocate memory: you tried to allocate 52428800000 bytes. Error code 12"), 2,
     "error: not enough memory (one allocation of 52.4 GB): what was asked is too large for "
     "this machine; give smaller sizes (--hidden, --guide-hidden, --batch-size"),
    (MemoryError(), 2, "error: not enough memory: what was asked"),
    (RuntimeError("a bug"), 1, "internal error: RuntimeError: a bug"),
], ids=["torch", "python", "other"])
def test_an_allocation_the_machine_cannot_make_is_one_line_naming_the_sizes(
        ws: Path, capsys, monkeypatch, error: Exception, code: int, said: str) -> None:
    # a guide of 100,000 mixture components had ended as an internal error (stop 58)
    def allocate(*a, **k):
        raise error

    monkeypatch.setattr("rfe_pyro.inference.workflow.train_run", allocate)
    before = tree_state(ws)
    assert main([*T, "--out", "new"]) == code
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(said), err
    assert tree_state(ws) == before


def test_ctrl_c_stops_with_one_line(ws: Path, capsys, monkeypatch) -> None:
    from rfe_pyro.inference import losses

    def interrupt(*a, **k):
        raise KeyboardInterrupt

    # the default recipe's fit is cut: each step's losses come from cut_step
    monkeypatch.setattr(losses, "svi_loss", interrupt)
    before = tree_state(ws)
    assert main([*T, "--out", "r", "--force"]) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "interrupted" in err[0] and "no checkpoint" in err[0]
    assert tree_state(ws) == before


@pytest.mark.parametrize("error, code", [("training", 1), ("usage", 2)])
def test_a_failed_demo_step_keeps_its_exit_code(tmp_path: Path, capsys, monkeypatch,
                                                error: str, code: int) -> None:
    """rfe demo exits as its failed step did (a refused fit 1, a user's mistake 2) and leaves
    no folder."""
    from rfe_pyro.cli import simulation
    from rfe_pyro.cli.common import CLIError
    from rfe_pyro.inference.train_config import TrainingError

    def fail(args):
        raise TrainingError("refused") if error == "training" else CLIError("bad input")

    monkeypatch.setattr(simulation, "_cmd_simulate", fail)
    assert main(["demo", "--out", str(tmp_path / "d")]) == code
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == "error: rfe demo: simulation failed; nothing was written"
    assert not (tmp_path / "d").exists() and list(tmp_path.iterdir()) == []


def test_the_demo_refits_the_guide_from_one_start(tmp_path: Path, monkeypatch) -> None:
    """rfe demo keeps to its 5 minutes: one start of the refit, not the default's two."""
    import rfe_pyro.cli as cli
    from rfe_pyro.cli.demo import DEMO_GUIDE_START

    real, calls = cli.main, []
    # the steps stand in: simulate succeeds, train fails, so nothing runs and nothing stays
    monkeypatch.setattr(cli, "main", lambda argv: calls.append(argv) or (
        1 if argv[0] == "train" else 0))
    assert real(["demo", "--out", str(tmp_path / "d")]) == 1
    train = next(c for c in calls if c[0] == "train")
    assert train[train.index("--guide-start") + 1] == DEMO_GUIDE_START == "built"
    assert list(tmp_path.iterdir()) == []


def test_a_closed_output_pipe_stops_quietly(tmp_path: Path, capsys, monkeypatch) -> None:
    import io

    class Closed(io.StringIO):
        def write(self, text: str) -> int:
            raise BrokenPipeError(32, "Broken pipe")

    monkeypatch.setattr("sys.stdout", Closed())
    # `rfe tire --plot F | head`: the figure is written, then its line meets a closed pipe
    assert main(["tire", "--plot", str(tmp_path / "t.png")]) == 141
    assert capsys.readouterr().err == "" and (tmp_path / "t.png").is_file()


def test_failed_save_leaves_the_old_run_loadable(ws: Path, capsys, monkeypatch) -> None:
    import rfe_pyro.inference.workflow as compose

    real = compose.save_run

    def broken(run_dir, **kw):
        real(run_dir, **kw)
        raise OSError("disk full (simulated)")

    monkeypatch.setattr(compose, "save_run", broken)
    before = tree_state(ws / "r")
    assert main([*T, "--out", "r", "--force"]) == 1
    assert "disk full" in capsys.readouterr().err
    assert tree_state(ws / "r") == before
    load_run(ws / "r")


def test_force_replaces_a_run_whole(ws: Path) -> None:
    assert main(["evaluate", "r", "--max-rows", "200", "--no-oracle", "--quiet"]) == 0
    (ws / "r" / "reference").mkdir()  # stands for an earlier reference
    assert main([*T, "--out", "r", "--force"]) == 0
    assert not (ws / "r" / "eval").exists() and not (ws / "r" / "reference").exists()
    load_run(ws / "r")
    assert (ws / "u" / "README.md").read_text() == "mine\n"


def test_outputs_have_ordinary_modes(ws: Path) -> None:
    assert main([*T, "--out", "new"]) == 0
    mask = os.umask(0)
    os.umask(mask)
    assert (ws / "new").stat().st_mode & 0o777 == 0o777 & ~mask
    for p in (ws / "new").iterdir():
        assert p.stat().st_mode & 0o777 == 0o666 & ~mask, p


def test_evaluate_finds_the_data_from_any_folder(ws: Path, monkeypatch) -> None:
    monkeypatch.chdir(ws / "u")
    assert main(["evaluate", "../r", "--max-rows", "200", "--no-oracle", "--quiet"]) == 0
    metrics = json.loads((ws / "r" / "eval" / "metrics.json").read_text())
    assert Path(metrics["data"]["test"]["path"]) == (ws / "d" / "test.parquet")
    assert len(metrics["data"]["test"]["sha256"]) == 64
    assert "../d/test.parquet" in (ws / "r" / "eval" / "report.md").read_text()
    # moved together with its data, the run still finds it (by its relative path)
    shutil.move(ws / "d", ws / "u" / "d")
    shutil.move(ws / "r", ws / "u" / "r")
    assert main(["evaluate", "r", "--max-rows", "200", "--no-oracle", "--quiet",
                 "--force"]) == 0


def test_metrics_json_is_strict(ws: Path) -> None:
    assert main(["evaluate", "r", "--max-rows", "200", "--quiet"]) == 0
    text = (ws / "r" / "eval" / "metrics.json").read_text()
    json.loads(text, parse_constant=lambda c: pytest.fail(f"{c} in metrics.json"))


def test_replaced_dataset_has_no_stale_figures(tmp_path: Path) -> None:
    from matplotlib.figure import Figure

    from rfe_pyro.simulation.dataset import write_dataset

    df = pd.DataFrame({"kappa": [0.0], "alpha": [0.0], "Fz": [4000.0], "Fx": [0.0],
                       "Fy": [0.0]})
    meta = {"tire_front": {"copy": "tire_front.tir"}, "tire_rear": {"copy": "tire_front.tir"}}
    write_dataset(tmp_path / "d", df, df, meta, figures={"coverage.png": Figure()})
    assert (tmp_path / "d" / "coverage.png").is_file()
    write_dataset(tmp_path / "d", df, df, meta, force=True)  # as `simulate --no-figures`
    assert not (tmp_path / "d" / "coverage.png").exists()


@pytest.mark.parametrize("command", ["tire", "simulate", "train", "evaluate", "reference",
                                     "demo", "estimate", "fusion-fit", "export"])
def test_help_names_every_flag(command: str, capsys) -> None:
    with pytest.raises(SystemExit):
        main([command, "--help"])
    out = capsys.readouterr().out
    assert "(default: None)" not in out
    from rfe_pyro.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command").choices[command]
    for action in sub._actions:
        assert action.help, f"rfe {command} {action.option_strings or action.dest} has no help"


def test_an_unconverged_run_says_so_in_its_report(ws: Path) -> None:
    assert main([*T, "--out", "short", "--steps", "30"]) == 0  # 30 steps: not converged
    assert main(["evaluate", "short", "--max-rows", "200", "--no-oracle", "--quiet"]) == 0
    metrics = json.loads((ws / "short" / "eval" / "metrics.json").read_text())
    assert metrics["training"]["converged"] is False
    assert "did not converge" in (ws / "short" / "eval" / "report.md").read_text()
    # and the other way: the session's run, trained to early stopping, carries no warning
    assert main(["evaluate", "r", "--max-rows", "200", "--no-oracle", "--quiet"]) == 0
    assert json.loads((ws / "r" / "eval" / "metrics.json").read_text())["training"]["converged"]
    assert "did not converge" not in (ws / "r" / "eval" / "report.md").read_text()
