"""`rfe estimate` on several logs (files or folders of them): the run loaded once, each log's
output named after it in the folder --out and equal to a one-log run's, all outputs written
or none; every mistake refused in one line before any work."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from rfe_pyro.cli import main


@pytest.fixture
def logs(small_dataset: Path, tmp_path: Path) -> Path:
    """A folder of three logs, one run each: two Parquet, one CSV."""
    df = pd.read_parquet(small_dataset / "test.parquet")
    folder = tmp_path / "logs"
    folder.mkdir()
    for i, run in enumerate(df["run_id"].unique()[:3]):
        part = df[df["run_id"] == run]
        if i == 1:
            part.to_csv(folder / f"run{i}.csv", index=False)
        else:
            part.to_parquet(folder / f"run{i}.parquet")
    return folder


def _read(path: Path) -> pd.DataFrame:
    return pd.read_parquet(path) if path.suffix == ".parquet" else pd.read_csv(path)


def _one_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_a_folder_of_logs_gives_each_logs_own_estimates(small_run: Path, logs: Path,
                                                        tmp_path: Path, capsys) -> None:
    out, summ, figs = tmp_path / "est", tmp_path / "s.json", tmp_path / "figs"
    assert main(["estimate", str(small_run), "--data", str(logs), "--out", str(out),
                 "--summary", str(summ), "--plot", str(figs), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir()) == ["run0.parquet", "run1.csv",
                                                    "run2.parquet"]
    assert sorted(p.name for p in figs.iterdir()) == ["run0.png", "run1.png", "run2.png"]
    assert all(p.stat().st_size > 10_000 for p in figs.iterdir())
    assert "wrote 3 figures into" in printed
    assert "of 3 logs" in printed and printed.count("against the log's mu") == 3
    s = json.loads(summ.read_text())
    assert [Path(x["log"]).name for x in s["logs"]] == ["run0.parquet", "run1.csv",
                                                       "run2.parquet"]
    assert s["rows"] == sum(x["rows"] for x in s["logs"])
    for log in sorted(logs.iterdir()):  # each as `rfe estimate` on that log alone writes it
        alone = tmp_path / f"alone-{log.stem}{log.suffix}"
        assert main(["estimate", str(small_run), "--data", str(log), "--out", str(alone),
                     "--quiet"]) == 0
        pd.testing.assert_frame_equal(_read(out / log.name), _read(alone))
        assert next(x for x in s["logs"] if Path(x["log"]) == log)["rows"] == len(_read(log))


def test_files_and_folders_mix_and_out_format_sets_every_outputs(
        small_run: Path, logs: Path, tmp_path: Path) -> None:
    extra = tmp_path / "extra.parquet"
    (logs / "run0.parquet").rename(extra)
    out = tmp_path / "est"
    assert main(["estimate", str(small_run), "--data", str(logs), str(extra), "--out",
                 str(out), "--out-format", "csv", "--quiet"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["extra.csv", "run1.csv", "run2.csv"]
    # a folder holding a single log is still a batch: its output goes into the folder --out
    one = tmp_path / "one"
    one.mkdir()
    extra.rename(one / "x.parquet")
    assert main(["estimate", str(small_run), "--data", str(one), "--out",
                 str(tmp_path / "est1"), "--quiet"]) == 0
    assert [p.name for p in (tmp_path / "est1").iterdir()] == ["x.parquet"]


def test_a_log_refused_half_way_leaves_no_output_and_earlier_files_intact(
        small_run: Path, logs: Path, tmp_path: Path, capsys) -> None:
    # the last log's bad row lies past the rows read before the batch starts: the first two
    # logs are estimated, then the third is refused; none of the three outputs is written,
    # the folder --out made for them is removed, and a file there before stays as it was
    last = logs / "run2.parquet"
    df = pd.read_parquet(last)
    df.loc[df.index[-1], "Fx"] = np.nan
    df.to_parquet(last)
    out, figs = tmp_path / "est", tmp_path / "figs"
    args = ["estimate", str(small_run), "--data", str(logs), "--out", str(out), "--quiet",
            "--chunk-rows", "1100", "--plot", str(figs)]
    assert main(args) == 2
    line = _one_line(capsys)
    assert str(last) in line and "column 'Fx'" in line and "--invalid-rows skip" in line
    assert not out.exists() and not figs.exists()
    out.mkdir()
    (out / "run0.parquet").write_bytes(b"an earlier output")
    assert main([*args, "--force"]) == 2
    assert [p.name for p in out.iterdir()] == ["run0.parquet"]
    assert (out / "run0.parquet").read_bytes() == b"an earlier output"
    # with --invalid-rows skip the same batch goes through and that row is written unestimated
    assert main([*args, "--force", "--invalid-rows", "skip"]) == 0
    got = pd.read_parquet(out / "run2.parquet")
    assert not got["valid"].iloc[-1] and got["valid"].iloc[:-1].all()


def test_a_mistake_in_the_last_log_is_refused_before_any_is_estimated(
        small_run: Path, logs: Path, tmp_path: Path, capsys) -> None:
    last = logs / "run2.parquet"
    pd.read_parquet(last).drop(columns=["Fy"]).to_parquet(last)
    out = tmp_path / "est"
    assert main(["estimate", str(small_run), "--data", str(logs), "--out", str(out),
                 "--quiet"]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and str(last) in err[0] and "Fy" in err[0], err
    assert "estimated" not in captured.out and not out.exists()


@pytest.mark.parametrize("case, message", [
    ("out-file", r"--out .*est\.parquet: several logs are written into a folder"),
    ("out-file-compressed", r"--out .*est\.csv\.gz: several logs are written into a folder, "
                            r"one output each named after its log; give a folder, e\.g\. "
                            r"--out .*est-estimates$"),
    ("out-is-file", r"--out .*: several logs are written into a folder"),
    ("same-stem", r"--data .*run1\.csv and .*run1\.parquet: would both be written to"),
    ("twice", r"--data .*run0\.parquet: given twice"),
    ("replace-log", r"--out .*: would replace the log .*run0\.parquet"),
    ("among-logs", r"--out .*logs: is a folder of logs given to --data"),
    ("exists", r"--out .*run0\.parquet.*--force"),
    ("plot", r"--plot .*mu\.png: several logs draw a figure each into a folder"),
    ("plot-exists", r"--plot .*run1\.png.*--force"),
    ("format-one", r"--out-format: sets the outputs' format of several logs"),
    ("empty", r"--data .*empty: holds no \.parquet or \.csv log; give"),
    ("packed", r"--data .*packed: holds no \.parquet or \.csv log \(it holds 1 compressed "
               r"file\(s\) not read, run0\.csv\.zst: decompress them\)"),
    ("measurements", r"--data .*measurements: holds no \.parquet or \.csv log \(it holds 2 "
                     r"file\(s\) of other formats, drive1\.mf4: an ASAM MDF measurement "
                     r"\(CANape, INCA\); export its channels as CSV or Parquet"),
    ("missing", r"--data .*nowhere: no such file or folder"),
])
def test_batch_mistakes_are_refused_in_one_line_with_nothing_written(
        small_run: Path, logs: Path, tmp_path: Path, capsys, case: str, message: str) -> None:
    import re

    out = tmp_path / "est"
    data: list[str] = [str(logs)]
    extra: list[str] = []
    if case == "out-file":
        out = tmp_path / "est.parquet"
    elif case == "out-file-compressed":
        out = tmp_path / "est.csv.gz"
    elif case == "out-is-file":
        out.write_text("not a folder")
    elif case == "same-stem":
        pd.read_parquet(logs / "run0.parquet").to_parquet(logs / "run1.parquet")
        extra = ["--out-format", "parquet"]  # each in its own format, they would not clash
    elif case == "twice":
        data.append(str(logs / "run0.parquet"))
    elif case == "replace-log":
        data, out = [str(logs / "run0.parquet"), str(logs / "run1.csv")], logs
    elif case == "among-logs":
        out, extra = logs, ["--out-format", "parquet"]
    elif case == "exists":
        out.mkdir()
        (out / "run0.parquet").write_text("an earlier output")
    elif case == "plot":
        extra = ["--plot", str(tmp_path / "mu.png")]
    elif case == "plot-exists":
        (tmp_path / "figs").mkdir()
        (tmp_path / "figs" / "run1.png").write_text("an earlier figure")
        extra = ["--plot", str(tmp_path / "figs")]
    elif case == "format-one":
        data, out = [str(logs / "run0.parquet")], tmp_path / "one.parquet"
        extra = ["--out-format", "csv"]
    elif case == "empty":
        (tmp_path / "empty").mkdir()
        data = [str(tmp_path / "empty")]
    elif case == "missing":
        data.append(str(tmp_path / "nowhere"))
    elif case == "measurements":
        (tmp_path / "measurements").mkdir()
        for name in ("drive1.mf4", "drive2.MF4"):
            (tmp_path / "measurements" / name).write_bytes(b"MDF     4.10    ")
        data = [str(tmp_path / "measurements")]
    elif case == "packed":
        (tmp_path / "packed").mkdir()
        (tmp_path / "packed" / "run0.csv.zst").write_bytes(b"\x28\xb5\x2f\xfd")
        data = [str(tmp_path / "packed")]
    before = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*")}
    assert main(["estimate", str(small_run), "--data", *data, "--out", str(out), "--quiet",
                 *extra]) == 2
    line = _one_line(capsys)
    assert re.search(message, line), line
    assert {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*")} == before


def test_compressed_logs_in_a_folder_give_the_plain_logs_outputs(
        small_run: Path, logs: Path, tmp_path: Path) -> None:
    # a logger's archive (run1.csv.gz, a ZIP of one CSV) is read as it is, its output and
    # figure named after the log, not after "run1.csv"
    import gzip
    import zipfile

    packed = tmp_path / "packed"
    packed.mkdir()
    plain = logs / "run1.csv"
    (packed / "run1.csv.gz").write_bytes(gzip.compress(plain.read_bytes()))
    with zipfile.ZipFile(packed / "run9.zip", "w") as z:
        z.write(plain, "run9.csv")
    out, summ, figs = tmp_path / "est", tmp_path / "s.json", tmp_path / "figs"
    assert main(["estimate", str(small_run), "--data", str(packed), "--out", str(out),
                 "--summary", str(summ), "--plot", str(figs), "--quiet"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["run1.csv", "run9.csv"]
    assert sorted(p.name for p in figs.iterdir()) == ["run1.png", "run9.png"]
    alone = tmp_path / "alone.csv"
    assert main(["estimate", str(small_run), "--data", str(plain), "--out", str(alone),
                 "--quiet"]) == 0
    for name in ("run1.csv", "run9.csv"):
        pd.testing.assert_frame_equal(_read(out / name), _read(alone))
    said = [x["csv"] for x in json.loads(summ.read_text())["logs"]]
    assert [x["compression"] for x in said] == ["gzip", "zip"]


#: a small grid of settings, so the CLI's fit takes seconds
_GRID = ["--temper", "0.03", "1", "--drift", "0.01", "--hazard", "5", "--floor", "0", "0.05"]


def test_fusion_fit_on_a_folder_of_logs_scores_each_logs_runs_as_their_own(
        small_run: Path, logs: Path, tmp_path: Path) -> None:
    # the folder's logs give the scores of one log holding them all with distinct run ids;
    # logs whose runs share an id (each log a run "1") are still fitted run by run, not as
    # one road spliced from all of them
    frames = [_read(p) for p in sorted(logs.iterdir())]
    whole = tmp_path / "whole.parquet"
    pd.concat(frames, ignore_index=True).to_parquet(whole)
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    base = ["fusion-fit", str(small_run), "--quiet", *_GRID]
    assert main([*base, "--out", str(a), "--data", str(whole)]) == 0
    assert main([*base, "--out", str(b), "--data", str(logs)]) == 0
    da, db = json.loads(a.read_text()), json.loads(b.read_text())
    assert db["data"].startswith("3 logs") and len(db["logs"]) == 3
    assert db["sequences"] == da["sequences"] and db["rows"] == da["rows"]
    for sa, sb in zip(da["scores"], db["scores"], strict=True):
        assert sa["log_score"] == pytest.approx(sb["log_score"], abs=1e-9)
    same = tmp_path / "same"
    same.mkdir()
    for i, f in enumerate(frames):
        f.assign(run_id=1).to_parquet(same / f"log{i}.parquet")
    c = tmp_path / "c.json"
    assert main([*base, "--out", str(c), "--data", str(same)]) == 0
    dc = json.loads(c.read_text())
    assert dc["sequences"] == da["sequences"]
    for sa, sc in zip(da["scores"], dc["scores"], strict=True):
        assert sa["log_score"] == pytest.approx(sc["log_score"], abs=1e-9)


def test_fusion_fit_refuses_a_mistake_in_its_last_log_before_fitting(
        small_run: Path, logs: Path, tmp_path: Path, capsys) -> None:
    last = logs / "run2.parquet"
    pd.read_parquet(last).drop(columns=["mu"]).to_parquet(last)
    out = tmp_path / "fit.json"
    assert main(["fusion-fit", str(small_run), "--quiet", "--out", str(out), "--data",
                 str(logs), *_GRID]) == 2
    line = _one_line(capsys)
    assert str(last) in line and "mu" in line and not out.exists()


def test_a_log_whose_runs_have_names_gives_the_estimates_of_numbered_runs(
        small_run: Path, logs: Path, tmp_path: Path) -> None:
    # until stop 52 a run_id such as "2026-05-01 run 3" stopped rfe estimate with an
    # internal error; fusion-fit's validation split reads such ids too
    df = pd.concat([_read(p) for p in sorted(logs.iterdir())], ignore_index=True)
    numbered, named = tmp_path / "numbered.parquet", tmp_path / "named.parquet"
    df.to_parquet(numbered)
    df.assign(run_id="2026-05-01 run " + df["run_id"].astype(str)).to_parquet(named)
    a, b = tmp_path / "a.parquet", tmp_path / "b.parquet"
    for src, out in ((numbered, a), (named, b)):
        assert main(["estimate", str(small_run), "--data", str(src), "--out", str(out),
                     "--quiet"]) == 0
    ea, eb = pd.read_parquet(a), pd.read_parquet(b)
    assert eb["run_id"].str.startswith("2026-05-01 run ").all()
    pd.testing.assert_frame_equal(ea.drop(columns="run_id"), eb.drop(columns="run_id"))


def test_the_library_refuses_an_output_onto_a_log(small_run: Path, logs: Path) -> None:
    from rfe_pyro import load_run
    from rfe_pyro.data.validation import DataError
    from rfe_pyro.inference.estimate import estimate_logs

    run = load_run(small_run)
    a, b = logs / "run0.parquet", logs / "run2.parquet"
    before = b.read_bytes()
    with pytest.raises(DataError, match="is a log to estimate"):
        estimate_logs(run.model, run.guide, [(a, b), (b, logs / "x.parquet")],
                      tuple(run.config["model"]["observe"]))
    assert b.read_bytes() == before and not (logs / "x.parquet").exists()


def test_logs_side_by_side_in_processes_give_the_same_outputs(small_run: Path, logs: Path,
                                                             tmp_path: Path) -> None:
    # each log's output the same bytes from two worker processes as from this one; the
    # figures drawn from the finished outputs either way
    a, b = tmp_path / "a", tmp_path / "b"
    base = ["estimate", str(small_run), "--data", str(logs), "--quiet", "--plot"]
    assert main([*base, str(tmp_path / "fa"), "--out", str(a)]) == 0
    assert main([*base, str(tmp_path / "fb"), "--out", str(b), "--workers", "2"]) == 0
    for p in sorted(a.iterdir()):
        assert p.read_bytes() == (b / p.name).read_bytes(), p.name
    assert sorted(p.name for p in (tmp_path / "fb").iterdir()) == [
        "run0.png", "run1.png", "run2.png"]
    # a folder of one log with --workers: estimated here, with its rows' progress and figure
    one = tmp_path / "one"
    one.mkdir()
    (logs / "run0.parquet").rename(one / "run0.parquet")
    assert main([*base, str(tmp_path / "fc"), "--out", str(tmp_path / "c"), "--data",
                 str(one), "--workers", "2"]) == 0
    assert (tmp_path / "c" / "run0.parquet").read_bytes() == (a / "run0.parquet").read_bytes()
    assert [p.name for p in (tmp_path / "fc").iterdir()] == ["run0.png"]


def test_a_refusal_in_a_worker_leaves_nothing_written(small_run: Path, logs: Path,
                                                      tmp_path: Path, capsys) -> None:
    last = logs / "run2.parquet"
    df = pd.read_parquet(last)
    df.loc[df.index[-1], "Fx"] = np.nan
    df.to_parquet(last)
    out = tmp_path / "est"
    assert main(["estimate", str(small_run), "--data", str(logs), "--out", str(out),
                 "--quiet", "--chunk-rows", "1100", "--workers", "2"]) == 2
    line = _one_line(capsys)
    assert str(last) in line and "column 'Fx'" in line and not out.exists()
    assert main(["estimate", str(small_run), "--data", str(logs), "--out", str(out),
                 "--quiet", "--workers", "0"]) == 2
    assert "--workers 0: must be >= 1" in _one_line(capsys)


def test_a_log_of_training_rows_is_said_to_be_one_per_log(small_run: Path, small_dataset: Path,
                                                          logs: Path, tmp_path: Path,
                                                          capsys) -> None:
    # scored against its mu, a log cut from the training file gives no held-out figure: each
    # log's summary counts its training rows, in this process and in workers (stop 57)
    train = pd.read_parquet(small_dataset / "train.parquet")
    train[train["run_id"] == train["run_id"].iloc[0]].to_csv(logs / "seen.csv", index=False,
                                                             float_format="%g")
    for extra in ([], ["--workers", "2"]):
        out, summary = tmp_path / f"o{len(extra)}", tmp_path / f"s{len(extra)}.json"
        assert main(["estimate", str(small_run), "--data", str(logs), "--out", str(out),
                     "--summary", str(summary), "--quiet", *extra]) == 0
        got = {Path(s["log"]).name: s for s in json.loads(summary.read_text())["logs"]}
        seen = got.pop("seen.csv")
        assert seen["rows_training"] == seen["rows_scored_training"] == seen["rows"]
        assert seen["warnings"]["training_rows"] == "warning"
        assert all(s["rows_training"] == 0 and "training_rows" not in s["warnings"]
                   for s in got.values())
        captured = capsys.readouterr()
        assert "seen.csv: warning: " in captured.err and "no held-out figure" in captured.err
        assert captured.out.count("training rows: no held-out figure") == 1


@pytest.mark.parametrize("fmt", ["csv.gz", "csv.bz2", "csv.xz"])
def test_compressed_outputs_hold_the_plain_outputs_bytes_the_same_each_time(
        small_run: Path, logs: Path, tmp_path: Path, fmt: str) -> None:
    import bz2
    import gzip
    import lzma

    decompress = {"csv.gz": gzip.decompress, "csv.bz2": bz2.decompress,
                  "csv.xz": lzma.decompress}[fmt]
    log = logs / "run1.csv"

    def estimate(out: Path, *flags: str) -> bytes:
        assert main(["estimate", str(small_run), "--data", str(log), "--out", str(out),
                     *flags, "--quiet"]) == 0
        return out.read_bytes()

    for rows in ("1048576", "500"):  # in one chunk and in many: one stream either way
        plain = estimate(tmp_path / f"plain{rows}.csv", "--chunk-rows", rows)
        packed = estimate(tmp_path / f"a{rows}.{fmt}", "--chunk-rows", rows, "--plot",
                          str(tmp_path / f"{rows}.png"))
        assert decompress(packed) == plain
        assert (tmp_path / f"{rows}.png").stat().st_size > 10_000  # drawn from the packed
    # the same bytes each time (no time or file name inside), whatever the suffix's case
    assert estimate(tmp_path / f"b.{fmt.upper()}") == (tmp_path / f"a1048576.{fmt}").read_bytes()
    plain = (tmp_path / "plain1048576.csv").read_bytes()
    # a folder's logs, each into the format given
    out = tmp_path / "est"
    assert main(["estimate", str(small_run), "--data", str(logs), "--out", str(out),
                 "--out-format", fmt, "--quiet"]) == 0
    assert sorted(p.name for p in out.iterdir()) == [f"run{i}.{fmt}" for i in range(3)]
    assert decompress((out / f"run1.{fmt}").read_bytes()) == plain


@pytest.mark.parametrize("name, message", [
    ("est.zip", r"--out .*est\.zip: unknown output format '\.zip'; a ZIP archive is not "
                r"written chunk by chunk: use \.csv\.gz$"),
    ("est.parquet.gz", r"unknown output format '\.gz'; Parquet compresses its own columns: "
                       r"use \.parquet$"),
    ("est.txt", r"unknown output format '\.txt'; use \.parquet, \.csv, \.csv\.gz, "
                r"\.csv\.bz2, \.csv\.xz$")])
def test_an_output_format_not_written_is_refused_in_one_line(
        small_run: Path, logs: Path, tmp_path: Path, capsys, name: str, message: str) -> None:
    import re

    before = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*")}
    assert main(["estimate", str(small_run), "--data", str(logs / "run1.csv"), "--out",
                 str(tmp_path / name), "--quiet"]) == 2
    line = _one_line(capsys)
    assert re.search(message, line), line
    assert {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*")} == before
