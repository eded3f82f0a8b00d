"""`rfe estimate` on a log: every row gets its per-sample and fused posterior; streaming in
chunks gives the same answer as one pass; CSV and Parquet both work."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from rfe_pyro import load_run
from rfe_pyro.cli import main

COLUMNS = ("mu_mean", "mu_sd", "mu_q05", "mu_q50", "mu_q95", "excitation", "force_z",
           "mu_fused_mean", "mu_fused_sd", "mu_fused_q05", "mu_fused_q50", "mu_fused_q95")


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


def test_a_summary_never_replaces_a_runs_file_the_estimates_or_the_log(
        small_run: Path, log: Path, tmp_path: Path, capsys) -> None:
    import shutil

    run = tmp_path / "run"
    shutil.copytree(small_run, run)  # the shared run stays safe whatever this finds
    history = (run / "history.json").read_bytes()
    out = tmp_path / "est.csv"
    base = ["estimate", str(run), "--data", str(log), "--out", str(out), "--quiet", "--force"]
    for summary, says in ((run / "history.json", "is a file of the rfe run"),
                          (out, "where the estimates"), (log, "is an input log")):
        capsys.readouterr()
        assert main([*base, "--summary", str(summary)]) == 2, summary
        assert says in capsys.readouterr().err and not out.exists()
    assert (run / "history.json").read_bytes() == history
    load_run(run)  # still verified against its manifest
    assert main([*base, "--summary", str(tmp_path / "summary.json")]) == 0 and out.exists()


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


#: a small grid of settings, so the CLI's fit takes seconds
_GRID = ["--temper", "0.03", "1", "--drift", "0.01", "--hazard", "5", "--floor", "0", "0.05"]


def test_fusion_fit_writes_the_settings_that_estimate_uses(small_run: Path, log: Path,
                                                           tmp_path: Path, capsys) -> None:
    fit = tmp_path / "fit.json"
    assert main(["fusion-fit", str(small_run), "--out", str(fit), "--quiet", *_GRID]) == 0
    d = json.loads(fit.read_text())
    assert len(d["scores"]) == 4 and d["rule"] == "covering" and d["rows"] > 0
    out, err = capsys.readouterr()
    assert "the run's validation runs" in d["data"] and "chosen:" in out
    assert "standard error" in out and "is noise" not in err
    a, b = tmp_path / "a.parquet", tmp_path / "b.parquet"
    base = ["estimate", str(small_run), "--data", str(log), "--quiet"]
    assert main([*base, "--out", str(a), "--fusion", str(fit)]) == 0
    flags = [x for k in ("temper", "drift", "hazard", "floor") for x in (f"--{k}",
                                                                         str(d["best"][k]))]
    assert main([*base, "--out", str(b), *flags]) == 0
    fa, fb = pd.read_parquet(a), pd.read_parquet(b)
    assert np.array_equal(fa["mu_fused_sd"], fb["mu_fused_sd"])
    # a flag overrides the fit's setting
    c = tmp_path / "c.parquet"
    assert main([*base, "--out", str(c), "--fusion", str(fit), "--floor", "0.2"]) == 0
    assert pd.read_parquet(c)["mu_fused_sd"].median() > fa["mu_fused_sd"].median() + 0.05
    # a log with mu can be the fitting data instead
    e = tmp_path / "e.json"
    assert main(["fusion-fit", str(small_run), "--out", str(e), "--data", str(log),
                 "--quiet", *_GRID]) == 0
    assert json.loads(e.read_text())["data"] == str(log)
    # a fit on a few rows says it is noise (12 rows had been fitted as any other, stop 57)
    short = tmp_path / "short.csv"
    pd.read_csv(log).head(12).to_csv(short, index=False)
    capsys.readouterr()
    assert main(["fusion-fit", str(small_run), "--out", str(tmp_path / "s.json"), "--data",
                 str(short), "--quiet", *_GRID]) == 0
    assert "warning: a fit on 12 rows (4 sequences) is noise" in capsys.readouterr().err


def test_a_fit_per_vehicle_fuses_per_vehicle_and_refuses_another_fusion(
        small_run: Path, log: Path, tmp_path: Path, capsys) -> None:
    # its temper was chosen for four wheels' samples a filter: applied per wheel it had
    # been used silently (the demo's run on one test run: fused coverage 86.6 against 98.5 %)
    fit = tmp_path / "vehicle.json"
    assert main(["fusion-fit", str(small_run), "--out", str(fit), "--fuse", "vehicle",
                 "--quiet", *_GRID]) == 0
    a, b = tmp_path / "a.parquet", tmp_path / "b.parquet"
    base = ["estimate", str(small_run), "--data", str(log), "--fusion", str(fit), "--quiet"]
    assert main([*base, "--out", str(a)]) == 0  # the fit's own fusion, unasked
    assert main([*base, "--out", str(b), "--fuse", "vehicle"]) == 0
    ea, eb = pd.read_parquet(a), pd.read_parquet(b)
    assert np.array_equal(ea["mu_fused_mean"], eb["mu_fused_mean"])
    capsys.readouterr()
    c = tmp_path / "c.parquet"
    assert main([*base, "--out", str(c), "--fuse", "wheel"]) == 2
    assert ("its settings were fitted with --fuse vehicle, and this estimate asks for --fuse "
            "wheel") in capsys.readouterr().err and not c.exists()
    assert main([*base, "--out", str(c), "--fuse", "none"]) == 2
    assert "with --fuse none nothing is fused" in capsys.readouterr().err and not c.exists()


def test_fusion_fit_refusals(small_run: Path, log: Path, tmp_path: Path, capsys) -> None:
    fit = tmp_path / "fit.json"
    assert main(["fusion-fit", str(small_run), "--out", str(fit), "--quiet", *_GRID]) == 0
    other = tmp_path / "other.json"
    d = json.loads(fit.read_text())
    d["run_files"]["guide.pt"] = "0" * 64
    other.write_text(json.dumps(d))
    out = tmp_path / "est.parquet"
    base = ["estimate", str(small_run), "--data", str(log), "--out", str(out), "--quiet"]
    capsys.readouterr()
    assert main([*base, "--fusion", str(other)]) == 2
    assert "another estimator" in capsys.readouterr().err and not out.exists()
    (tmp_path / "junk.json").write_text("[1, 2]")
    assert main([*base, "--fusion", str(tmp_path / "junk.json")]) == 2
    assert "not a fusion fit" in capsys.readouterr().err and not out.exists()
    # a fit for the filter before stop 56 (no "filter"): its drift and hazard meant rates
    # this filter reads otherwise, so it is refused with the command that fits it again
    old = tmp_path / "old.json"
    old.write_text(json.dumps({k: v for k, v in json.loads(fit.read_text()).items()
                               if k != "filter"}))
    assert main([*base, "--fusion", str(old)]) == 2
    err = capsys.readouterr().err
    assert "before stop 56" in err and "rfe fusion-fit" in err and not out.exists()
    assert json.loads(fit.read_text())["filter"] == 2
    # bad candidates, an existing output, a log without mu: one line, nothing written
    before = fit.read_bytes()
    assert main(["fusion-fit", str(small_run), "--out", str(fit), "--quiet"]) == 2
    assert "--force" in capsys.readouterr().err and fit.read_bytes() == before
    new = tmp_path / "new.json"
    assert main(["fusion-fit", str(small_run), "--out", str(new), "--temper", "0"]) == 2
    assert "temper" in capsys.readouterr().err and not new.exists()
    nomu = tmp_path / "nomu.csv"
    pd.read_csv(log).drop(columns="mu").to_csv(nomu, index=False)
    assert main(["fusion-fit", str(small_run), "--out", str(new), "--data", str(nomu),
                 "--quiet"]) == 2
    assert "mu" in capsys.readouterr().err and not new.exists()
    # a row without its wheel: no sequence of the filter fitted per wheel has it
    nowheel = tmp_path / "nowheel.csv"
    rows = pd.read_csv(log)
    rows.loc[5, "wheel"] = None
    rows.to_csv(nowheel, index=False)
    assert main(["fusion-fit", str(small_run), "--out", str(new), "--data", str(nowheel),
                 "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "row 6, column 'wheel': no value" in err and "--invalid-rows skip" in err
    assert not new.exists()
    # a wheel written two ways (a trailing space): fitted as two sequences, so refused
    spaced = tmp_path / "spaced.csv"
    rows = pd.read_csv(log)
    rows.loc[rows.index[::7], "wheel"] += " "
    rows.to_csv(spaced, index=False)
    assert main(["fusion-fit", str(small_run), "--out", str(new), "--data", str(spaced),
                 "--quiet", *_GRID]) == 2
    err = capsys.readouterr().err
    assert "written more than one way, differing only in case or spaces (wheel " in err
    assert "'FL' / 'FL '" in err and "--fuse vehicle" in err and not new.exists()
    assert main(["fusion-fit", str(small_run), "--out", str(new), "--data", str(spaced),
                 "--quiet", "--fuse", "vehicle", *_GRID]) == 0  # per vehicle no wheel names


def test_a_wheel_written_two_ways_is_warned_of(small_run: Path, log: Path, tmp_path: Path,
                                               capsys) -> None:
    out, summ = tmp_path / "est.parquet", tmp_path / "s.json"
    base = ["estimate", str(small_run), "--out", str(out), "--summary", str(summ), "--quiet"]
    assert main([*base, "--data", str(log)]) == 0
    assert "more than one way" not in capsys.readouterr().err
    assert "alike_names" not in json.loads(summ.read_text())
    cased = tmp_path / "cased.csv"
    rows = pd.read_csv(log)
    first = rows["run_id"] == rows["run_id"].iloc[0]
    rows.loc[first & (rows["wheel"] == "RR") & (rows.index % 5 == 0), "wheel"] = "rr"
    rows.to_csv(cased, index=False)
    assert main([*base, "--data", str(cased), "--force"]) == 0
    err = capsys.readouterr().err
    run = rows["run_id"].iloc[0]
    assert (f"warning: 1 name is written more than one way, differing only in case or spaces "
            f"(wheel 'RR' / 'rr' in run_id {run}): each way is filtered as a sequence of its "
            "own") in err
    assert json.loads(summ.read_text())["alike_names"] == [{"run_id": [int(run)],
                                                            "wheel": ["RR", "rr"]}]


#: a logger's own names of the schema's columns (units in the names, other words)
_LOGGER = {"kappa": "SlipRatio", "alpha": "SlipAngle_deg", "Fz": "Fz_N", "Fx": "Fx_N",
           "Fy": "Fy_N", "t": "time", "mu": "friction"}


def _as_logged(log: Path, path: Path) -> Path:
    df = pd.read_csv(log)
    df["alpha"] = np.rad2deg(df["alpha"])
    df.rename(columns=_LOGGER).to_csv(path, index=False)
    return path


def test_a_log_with_its_own_column_names_and_units_gives_the_same_estimates(
        small_run: Path, log: Path, tmp_path: Path) -> None:
    logged = _as_logged(log, tmp_path / "logger.csv")
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    assert main(["estimate", str(small_run), "--data", str(log), "--out", str(a),
                 "--quiet"]) == 0
    mapping = ",".join(f"{k}={v}" for k, v in _LOGGER.items())
    assert main(["estimate", str(small_run), "--data", str(logged), "--out", str(b),
                 "--quiet", "--columns", mapping, "--alpha-unit", "deg"]) == 0
    ea, eb = pd.read_csv(a), pd.read_csv(b)
    assert list(ea.columns) == list(eb.columns) and "mu" in eb.columns
    # the degrees convert back to radians within rounding, so the estimates agree closely
    assert np.allclose(ea["mu_mean"], eb["mu_mean"], atol=1e-6)
    assert np.allclose(ea["mu_fused_mean"], eb["mu_fused_mean"], atol=1e-6)
    # the fusion fit reads the same log by the same mapping
    fit = tmp_path / "fit.json"
    assert main(["fusion-fit", str(small_run), "--out", str(fit), "--data", str(logged),
                 "--columns", mapping, "--alpha-unit", "deg", "--quiet", *_GRID]) == 0
    assert json.loads(fit.read_text())["rows"] == len(ea)


def test_a_spreadsheets_log_with_semicolons_and_decimal_commas_gives_the_same_estimates(
        small_run: Path, log: Path, tmp_path: Path, capsys) -> None:
    euro = tmp_path / "euro.csv"
    pd.read_csv(log).to_csv(euro, index=False, sep=";", decimal=",")
    a, b, summ = tmp_path / "a.csv", tmp_path / "b.csv", tmp_path / "s.json"
    assert main(["estimate", str(small_run), "--data", str(log), "--out", str(a),
                 "--quiet"]) == 0
    assert "note: read" not in capsys.readouterr().err
    assert main(["estimate", str(small_run), "--data", str(euro), "--out", str(b),
                 "--quiet", "--summary", str(summ)]) == 0
    assert f"note: read {euro} as semicolon-separated, decimal commas" in \
        capsys.readouterr().err
    pd.testing.assert_frame_equal(pd.read_csv(a), pd.read_csv(b))  # written as plain CSV
    assert json.loads(summ.read_text())["csv"] == {"sep": ";", "decimal": ",",
                                                  "encoding": "utf-8-sig"}


@pytest.mark.parametrize("columns, message", [
    (None, r"missing column\(s\) 'kappa', 'alpha', 'Fz', 'Fx', 'Fy'; .* map the file's own "
           r"names with --columns kappa=SlipRatio,alpha=SlipAngle_deg,Fz=Fz_N,Fx=Fx_N,Fy=Fy_N,"
           r"t=time,mu=friction --alpha-unit deg \(in Python: columns=\{'kappa': 'SlipRatio', "
           r".*'mu': 'friction'\}, alpha_unit='deg'\)$"),
    ("kappa=SR", r"mapped column\(s\) not in the file: kappa=SR; the file has .*'SlipRatio'"),
    ("kappa", r"column mapping 'kappa' must look like name=COLUMN"),
])
def test_a_wrong_column_mapping_is_refused_in_one_line_with_nothing_written(
        small_run: Path, log: Path, tmp_path: Path, capsys, columns, message) -> None:
    import re

    logged = _as_logged(log, tmp_path / "logger.csv")
    out = tmp_path / "est.csv"
    args = ["estimate", str(small_run), "--data", str(logged), "--out", str(out), "--quiet"]
    assert main([*args, *(["--columns", columns] if columns else [])]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and re.search(message, err[0]), err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["log.csv", "logger.csv"]


def test_fusion_fit_refuses_column_flags_without_a_log(small_run: Path, tmp_path: Path,
                                                       capsys) -> None:
    out = tmp_path / "fit.json"
    assert main(["fusion-fit", str(small_run), "--out", str(out), "--columns",
                 "kappa=SR"]) == 2
    assert "pass --data" in capsys.readouterr().err and not out.exists()
    # --time-unit is the unit of the run's training file's t too (rfe train does not read
    # it, and a refusal of its step names that flag): it reaches the filter
    fits = [tmp_path / "s.json", tmp_path / "us.json"]
    for fit, unit in zip(fits, ("s", "us"), strict=True):
        assert main(["fusion-fit", str(small_run), "--out", str(fit), "--quiet", *_GRID,
                     "--time-unit", unit]) == 0
    a, b = (json.loads(f.read_text()) for f in fits)
    assert a["rows"] == b["rows"] and a["scores"] != b["scores"]


def test_a_log_in_axes_of_the_other_sign_is_refused_and_its_minus_sign_mapping_reads_it(
        small_run: Path, log: Path, tmp_path: Path, capsys) -> None:
    # a slip angle defined the other way round passes every unit check and gave friction
    # of nonsense; it is refused in one line naming the fix, and the fix reads the log as
    # the original, to the bit
    flipped = tmp_path / "flipped.csv"
    df = pd.read_csv(log)
    df.assign(alpha=-df["alpha"]).to_csv(flipped, index=False)
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    args = ["estimate", str(small_run), "--quiet", "--data"]
    assert main([*args, str(flipped), "--out", str(b)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "e.g. --columns alpha=-alpha" in err[0], err
    assert not b.exists()
    assert main([*args, str(log), "--out", str(a)]) == 0
    assert main([*args, str(flipped), "--out", str(b), "--columns", "alpha=-alpha"]) == 0
    pd.testing.assert_frame_equal(pd.read_csv(a), pd.read_csv(b))


@pytest.mark.parametrize("clock", ["whole seconds", "float32 epoch", "no wheel column"])
def test_a_clock_coarser_than_the_samples_is_refused_for_fusion(
        small_run: Path, log: Path, tmp_path: Path, capsys, clock: str) -> None:
    # a wheel's samples sharing their instants fused each stretch as one instant, silently
    # (float32 epoch seconds: fused MAE 0.095 and 90 % coverage 73.1 % on the demo's run,
    # against 0.062 and 97.5 %); refused in one line, and the few duplicates a logger's
    # glitch writes still pass
    df = pd.read_csv(log)
    bad = {"whole seconds": df.assign(t=np.floor(df["t"])),
           "float32 epoch": df.assign(t=(1.7e9 + df["t"]).astype(np.float32)),
           "no wheel column": df.drop(columns="wheel")}[clock]
    src, out = tmp_path / "bad.parquet", tmp_path / "est.csv"
    bad.to_parquet(src)
    args = ["estimate", str(small_run), "--quiet", "--data"]
    assert main([*args, str(src), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "steps between samples are 0" in err[0], err
    assert not out.exists()
    assert main([*args, str(src), "--out", str(out), "--fuse", "none"]) == 0
    if clock == "no wheel column":  # the wheels fused as one: rows at one instant expected
        assert main([*args, str(src), "--out", str(out), "--fuse", "vehicle", "--force"]) == 0
    dup = pd.concat([df, df.iloc[::200]]).sort_values(["run_id", "t"], kind="stable")
    dup.to_parquet(src)
    assert main([*args, str(src), "--out", str(out), "--force"]) == 0


def test_a_log_holding_each_sample_twice_is_refused_as_such_for_fusion(
        small_run: Path, log: Path, tmp_path: Path, capsys) -> None:
    # every row written twice had been refused as a clock coarser than the samples, whose
    # fixes (float64 t, the wheel column) do not apply (stop 57)
    df = pd.read_csv(log)
    src, out = tmp_path / "twice.parquet", tmp_path / "est.csv"
    df.loc[df.index.repeat(2)].to_parquet(src)
    args = ["estimate", str(small_run), "--quiet", "--data", str(src), "--out", str(out)]
    assert main(args) == 2
    (err,) = capsys.readouterr().err.strip().splitlines()
    assert "rows repeat the row before exactly" in err and "drop_duplicates" in err
    assert not out.exists()
    assert main([*args, "--fuse", "none"]) == 0  # each row's own estimate is unaffected


def test_a_log_timed_in_milliseconds_is_refused_for_fusion_and_read_with_its_unit(
        small_run: Path, log: Path, tmp_path: Path, capsys) -> None:
    # t in ms made every sample a change point (at the default hazard the filter forgot all
    # between samples 10 "s" apart), with no other sign; refused in one line naming the fix,
    # which gives the seconds log's estimates; without fusion t is not used
    in_ms = tmp_path / "ms.csv"
    df = pd.read_csv(log)
    df.assign(t=df["t"] * 1000).to_csv(in_ms, index=False)
    a, b, c = tmp_path / "a.csv", tmp_path / "b.csv", tmp_path / "c.csv"
    args = ["estimate", str(small_run), "--quiet", "--data"]
    assert main([*args, str(in_ms), "--out", str(b)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "the median step between samples is 10, " in err[0] and \
        "milliseconds (100 Hz): pass --time-unit ms" in err[0], err
    assert not b.exists()
    assert main([*args, str(log), "--out", str(a)]) == 0
    assert main([*args, str(in_ms), "--out", str(b), "--time-unit", "ms"]) == 0
    ea, eb = pd.read_csv(a), pd.read_csv(b)
    assert np.allclose(ea["t"], eb["t"], rtol=0, atol=1e-12)  # the output's t in seconds
    assert np.allclose(ea["mu_fused_mean"], eb["mu_fused_mean"], rtol=0, atol=1e-9)
    assert np.array_equal(ea["mu_mean"], eb["mu_mean"])
    assert main([*args, str(in_ms), "--out", str(c), "--fuse", "none"]) == 0
    # the fusion fit on such a log: the same refusal, and the same fit with the unit
    fits = [tmp_path / f"fit{i}.json" for i in range(3)]
    ff = ["fusion-fit", str(small_run), "--quiet", *_GRID, "--data"]
    assert main([*ff, str(in_ms), "--out", str(fits[0])]) == 2
    assert "pass --time-unit ms" in capsys.readouterr().err and not fits[0].exists()
    assert main([*ff, str(log), "--out", str(fits[1])]) == 0
    assert main([*ff, str(in_ms), "--out", str(fits[2]), "--time-unit", "ms"]) == 0
    fa, fb = (json.loads(f.read_text()) for f in fits[1:])
    assert fa["best"] == fb["best"]


def test_a_log_whose_line_of_units_says_ms_is_read_with_its_unit_or_refused(
        small_run: Path, log: Path, tmp_path: Path, capsys) -> None:
    # a logger's line of units under the header had been refused (remove it); now it is read
    # past and judged: its "ms" without --time-unit ms is refused in one line with that fix,
    # even without fusion (the output's t would be ms called seconds); with it, the log gives
    # the estimates of the same log without the line
    df = pd.read_csv(log).assign(t=lambda d: d["t"] * 1000)
    plain, lined = tmp_path / "plain.csv", tmp_path / "lined.csv"
    df.to_csv(plain, index=False)
    units = {"t": "ms", "kappa": "-", "alpha": "rad", "Fz": "N", "Fx": "N", "Fy": "N"}
    text = plain.read_text().splitlines(True)
    plain_units = ",".join(units.get(c, "") for c in df.columns) + "\n"
    lined.write_text(text[0] + plain_units + "".join(text[1:]))
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    args = ["estimate", str(small_run), "--quiet", "--data"]
    for extra in ([], ["--fuse", "none"]):
        assert main([*args, str(lined), "--out", str(b), *extra]) == 2
        (err,) = capsys.readouterr().err.strip().splitlines()
        assert "lined.csv: its line of units gives column 't' in 'ms'; read it so: " \
               "--time-unit ms" in err, err
        assert not b.exists()
    assert main([*args, str(plain), "--out", str(a), "--time-unit", "ms"]) == 0
    assert main([*args, str(lined), "--out", str(b), "--time-unit", "ms"]) == 0
    pd.testing.assert_frame_equal(pd.read_csv(a), pd.read_csv(b))


def test_wheels_whose_load_does_not_change_are_counted_and_warned_of(
        small_run: Path, log: Path, tmp_path: Path, capsys) -> None:
    # a static load (each wheel's median) passes every check and biases friction; it is
    # counted and warned of, the measured load is not
    static = tmp_path / "static.csv"
    df = pd.read_csv(log)
    df.assign(Fz=df.groupby(["run_id", "wheel"])["Fz"].transform("median")).to_csv(
        static, index=False)
    for path, rows in ((log, 0), (static, len(df))):
        summ = tmp_path / f"{path.stem}.json"
        assert main(["estimate", str(small_run), "--data", str(path), "--quiet", "--out",
                     str(tmp_path / f"est-{path.stem}.csv"), "--summary", str(summ)]) == 0
        assert json.loads(summ.read_text())["rows_constant_load"] == rows
        assert ("does not change" in capsys.readouterr().err) == bool(rows)


def test_forces_the_model_does_not_explain_are_counted_and_warned_of(
        small_run: Path, log: Path, tmp_path: Path, capsys) -> None:
    # forces drawn from the run's own model at the log's states and friction are explained
    # (the short test fit's own test log is not: 10.6 % of its rows); a softer tire's (two
    # thirds of those at every slip) are not, and cross the warning's 1 %
    import torch

    from rfe_pyro.data.tensors import TireData
    from rfe_pyro.inference.estimate import MISFIT_Z
    from rfe_pyro.inference.log_warnings import MISFIT_WARN_SHARE

    run = load_run(small_run)
    df = pd.read_csv(log)
    d = TireData.from_frame(df, ("Fx", "Fy"))
    torch.manual_seed(0)
    with torch.no_grad():
        f = run.model.likelihood_dist(d.mu, d.inputs).sample().double().numpy()
    own, softer = tmp_path / "own.csv", tmp_path / "softer.csv"
    df.assign(Fx=f[:, 0], Fy=f[:, 1]).to_csv(own, index=False)
    df.assign(Fx=f[:, 0] * 2 / 3, Fy=f[:, 1] * 2 / 3).to_csv(softer, index=False)
    shares = []
    for path in (own, softer):
        out, summ = tmp_path / f"est-{path.stem}.csv", tmp_path / f"{path.stem}.json"
        assert main(["estimate", str(small_run), "--data", str(path), "--quiet", "--out",
                     str(out), "--summary", str(summ)]) == 0
        n = json.loads(summ.read_text())["rows_misfit"]
        assert n == int((pd.read_csv(out)["force_z"] > MISFIT_Z).sum())
        shares.append(n / len(df))
        assert ("does not explain" in capsys.readouterr().err) == (shares[-1] >= 0.01)
    assert shares[0] < MISFIT_WARN_SHARE <= shares[1], shares


def test_force_z_is_each_forces_quantile_under_the_models_likelihood() -> None:
    import pyro.distributions as pdist
    import torch

    from rfe_pyro.inference.estimate import force_z

    class Model:
        def __init__(self, family) -> None:
            self.family = family

        def likelihood_dist(self, mu, inputs):
            loc = torch.stack([1000 * mu, -500 * mu], -1)
            return self.family(loc, torch.full_like(loc, 100.0)).to_event(1)

    mu = torch.tensor([0.5, 0.8], dtype=torch.float64)
    obs = torch.tensor([[500.0 + 250, -250.0 - 10], [800.0 - 50, -400.0 + 120]],
                       dtype=torch.float64)
    z = force_z(Model(pdist.Normal), mu, None, obs)
    np.testing.assert_allclose(z, [2.5, 1.2], rtol=1e-9)  # the larger |z| of each row
    student = force_z(Model(lambda loc, s: pdist.StudentT(4.0, loc, s)), mu, None, obs)
    assert np.isnan(student).all()  # no cdf: not judged


def test_constant_load_finds_the_wheels_whose_load_does_not_change() -> None:
    from rfe_pyro.inference.estimate import CONSTANT_LOAD_ROWS, constant_load

    rng = np.random.default_rng(0)
    n = CONSTANT_LOAD_ROWS
    fz = np.r_[np.full(n, 4000.0), 4000 + 100 * rng.standard_normal(n),  # static, measured
               np.round(4000 + 3 * rng.standard_normal(n)),  # 1 N steps: 0.075 %, static
               np.full(n - 1, 3000.0)]  # too few rows to tell
    wheel = np.repeat(["FL", "FR", "RL", "RR"], [n, n, n, n - 1])
    got = constant_load(pd.DataFrame({"run_id": "r", "wheel": wheel, "Fz": fz}))
    assert np.array_equal(got, np.repeat([True, False, True, False], [n, n, n, n - 1]))
    # without wheel names the whole table is one wheel
    assert not constant_load(pd.DataFrame({"Fz": fz})).any()
    assert constant_load(pd.DataFrame({"Fz": np.full(n, 5e3)})).all()


def test_rows_whose_median_friction_is_below_zero_are_counted_and_warned_of(
        small_run: Path, log: Path, tmp_path: Path, capsys) -> None:
    # the count is the output's, the warning comes with it, and it cuts both ways: the same
    # log with a fifth of its forces (a road far below the training's friction range) has
    # many times the simulated log's share (this short fit's own errors put a few there)
    from rfe_pyro.inference.log_warnings import BELOW_ZERO_WARN_SHARE

    weak = tmp_path / "weak.csv"
    df = pd.read_csv(log)
    df.assign(Fx=df["Fx"] * 0.2, Fy=df["Fy"] * 0.2).to_csv(weak, index=False)
    shares = []
    for src in (log, weak):
        out, summ = tmp_path / f"est_{src.stem}.csv", tmp_path / f"{src.stem}.json"
        assert main(["estimate", str(small_run), "--data", str(src), "--out", str(out),
                     "--summary", str(summ), "--quiet"]) == 0
        n = json.loads(summ.read_text())["rows_below_zero"]
        assert n == int((pd.read_csv(out)["mu_q50"] < 0).sum())
        err = [line for line in capsys.readouterr().err.strip().splitlines()
               if "median friction below 0" in line]
        assert err == ([] if n == 0 else [err[0]]), err
        shares.append(n / len(df))
        level = "warning" if shares[-1] >= BELOW_ZERO_WARN_SHARE else "note"
        assert n == 0 or err[0].startswith(f"{level}: {n:,} rows (")
    assert shares[1] > 0.03 and shares[1] > 3 * shares[0], shares
    assert shares[0] < BELOW_ZERO_WARN_SHARE <= shares[1], shares  # a note, then a warning


def test_rows_beyond_the_training_states_are_flagged_and_loads_in_kgf_named(
        small_run: Path, small_dataset: Path, log: Path, tmp_path: Path, capsys) -> None:
    # the run records the box of its training states; a log of its own training rows lies
    # within it (no row, no warning), the same rows with loads in kgf (which pass every unit
    # check, the forces' ratios to the load unchanged) lie beyond it, every one, and the
    # warning names the unit and its factor
    from rfe_pyro.data.io import load_table
    from rfe_pyro.data.state_range import StateRange

    train = load_table(small_dataset / "train.parquet")
    recorded = StateRange.from_dict(load_run(small_run).config["data"]["states"])
    assert recorded == StateRange.of_frame(train)
    own, kgf, few = tmp_path / "own.csv", tmp_path / "kgf.csv", tmp_path / "few.csv"
    rows = train[train["run_id"].isin(train["run_id"].unique()[:2])]
    rows.to_csv(own, index=False)
    rows.assign(**{c: rows[c] / 9.80665 for c in ("Fz", "Fx", "Fy")}).to_csv(kgf, index=False)
    heavy = rows.copy()  # a few rows above the training's loads: a note, not a warning
    heavy.iloc[:10, heavy.columns.get_loc("Fz")] = 1.2 * recorded.fz_max
    heavy.to_csv(few, index=False)
    assert 10 < 0.01 * len(rows)
    for src, want in ((own, 0), (kgf, len(rows)), (few, 10)):
        out, summ = tmp_path / f"est_{src.stem}.csv", tmp_path / f"{src.stem}.json"
        assert main(["estimate", str(small_run), "--data", str(src), "--out", str(out),
                     "--summary", str(summ), "--quiet"]) == 0
        s, est = json.loads(summ.read_text()), pd.read_csv(out)
        assert s["rows_beyond_training"] == int(est["beyond_training"].sum()) == want
        assert s["training_states"] == recorded.to_dict()
        err = [line for line in capsys.readouterr().err.splitlines() if "lie beyond" in line]
        # the summary names what was printed, by kind and level
        assert s["warnings"].get("beyond_training") == {own: None, kgf: "warning",
                                                        few: "note"}[src]
        if src == kgf:
            assert s["beyond_training"]["Fz below"] == want
            assert len(err) == 1 and err[0].startswith("warning: ") and "in kgf" in err[0] \
                and "9.80665" in err[0], err
        elif src == few:
            assert s["beyond_training"]["Fz above"] == want
            assert len(err) == 1 and err[0].startswith("note: ") and "kgf" not in err[0], err
        else:
            assert err == [] and not any(s["beyond_training"].values())
    # the test log (other maneuvers) sits mostly within: the flag is not a blanket
    out, summ = tmp_path / "est_log.csv", tmp_path / "log.json"
    assert main(["estimate", str(small_run), "--data", str(log), "--out", str(out),
                 "--summary", str(summ), "--quiet"]) == 0
    assert json.loads(summ.read_text())["rows_beyond_training"] < 0.1 * len(pd.read_csv(log))


def test_an_older_run_gets_its_states_from_its_training_file_or_says_it_cannot(
        small_run: Path, tmp_path: Path) -> None:
    import dataclasses

    from rfe_pyro.inference.workflow import run_state_range

    run = load_run(small_run)
    recorded = run_state_range(run)
    data = {k: v for k, v in run.config["data"].items() if k != "states"}
    older = dataclasses.replace(run, config={**run.config, "data": data})
    assert recorded is not None and run_state_range(older) == recorded
    gone = {**data, "files": {}}
    assert run_state_range(dataclasses.replace(run, config={**run.config, "data": gone})) is None


def test_rows_no_estimate_can_use_are_refused_or_written_unestimated(
        small_run: Path, log: Path, tmp_path: Path, capsys) -> None:
    # a logger's dropouts (NaN, inf) and a lifted wheel's load of 0: refused by default in
    # one line naming the file's row and the option, nothing written; with --invalid-rows
    # skip every row is written in order, those rows with NaN estimates and valid False,
    # the others as the log without those rows gives them, per sample and fused; a chunk
    # with no usable row at all is written too
    df = pd.read_csv(log)
    holes = df.copy()
    holes.loc[[5, 1500], "Fx"] = np.nan
    holes.loc[[7], "Fy"] = np.inf
    holes.loc[1000:1099, "Fz"] = 0.0  # a whole chunk of 100: none usable
    bad = holes.index.isin([5, 7, 1500, *range(1000, 1100)])
    src, kept = tmp_path / "holes.csv", tmp_path / "kept.csv"
    holes.to_csv(src, index=False)
    df[~bad].to_csv(kept, index=False)
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    base = ["estimate", str(small_run), "--quiet", "--chunk-rows", "100", "--data"]
    assert main([*base, str(src), "--out", str(b)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "row 6, column 'Fx'" in err[0] and "--invalid-rows skip" in err[0]
    assert not b.exists()
    summ = tmp_path / "s.json"
    assert main([*base, str(src), "--out", str(b), "--invalid-rows", "skip",
                 "--summary", str(summ)]) == 0
    assert main([*base, str(kept), "--out", str(a)]) == 0
    got, want = pd.read_csv(b), pd.read_csv(a)
    assert len(got) == len(df) and np.array_equal(got["t"], df["t"])
    assert np.array_equal(got["valid"].to_numpy(), ~bad)
    assert got.loc[bad, ["mu_mean", "mu_q50", "mu_fused_mean"]].isna().all().all()
    for c in ("mu_mean", "mu_sd", "mu_q05", "mu_q95"):
        np.testing.assert_array_equal(got.loc[~bad, c].to_numpy(), want[c].to_numpy())
    np.testing.assert_allclose(got.loc[~bad, "mu_fused_mean"], want["mu_fused_mean"],
                               atol=1e-9)
    s = json.loads(summ.read_text())
    assert s["rows"] == len(df) and s["rows_invalid"] == int(bad.sum())
    assert s["invalid"] == {"Fx not a finite number": 2, "Fy not a finite number": 1,
                            "Fz <= 0": 100}
    captured = capsys.readouterr()
    err = [line for line in captured.err.splitlines() if "no estimate" in line]
    assert len(err) == 1 and f"warning: {int(bad.sum())} rows" in err[0]
    # the rows estimated, not read, are what the first line counts (stop 57)
    assert f"estimated {int((~bad).sum()):,} of {len(df):,} rows in" in captured.out


def test_a_refusal_in_a_later_chunk_names_the_files_own_row(small_run: Path, log: Path,
                                                            tmp_path: Path, capsys) -> None:
    df = pd.read_csv(log)
    df.loc[2499, "kappa"] = 12.0  # percent, on the file's data row 2500
    src = tmp_path / "pct.csv"
    df.to_csv(src, index=False)
    assert main(["estimate", str(small_run), "--data", str(src), "--out",
                 str(tmp_path / "o.csv"), "--chunk-rows", "1000", "--quiet"]) == 2
    assert "row 2500, column 'kappa'" in capsys.readouterr().err


def test_the_read_outs_pieces_do_not_change_a_bit(small_run: Path, log: Path,
                                                 monkeypatch) -> None:
    # the pieces only bound the grid's temporaries (and keep them near the cache's size):
    # every element's ops are its own, so any piece size gives the same values (the same
    # bytes on the machines measured; in general to the last bit, where torch's vectorized
    # and scalar kernels meet: data.tensors.rows_per_chunk)
    from rfe_pyro.data.logs import iter_log
    from rfe_pyro.inference import estimate as E

    run = load_run(small_run)
    df = next(iter_log(log, 1 << 20, ("kappa", "alpha", "Fz", "Fx", "Fy")))
    grid = E.FusionConfig().points()
    got = []
    for piece in (E._PIECE, 97):
        monkeypatch.setattr(E, "_PIECE", piece)
        got.append(E.estimate_rows(run.model, run.guide, df, ("Fx", "Fy"), grid))
    pd.testing.assert_frame_equal(got[0][0], got[1][0], check_exact=False, rtol=1e-6,
                                  atol=1e-7)
    np.testing.assert_allclose(got[0][1], got[1][1], rtol=1e-6, atol=1e-6)


def test_fusion_fit_on_a_log_with_rows_no_estimate_can_use(small_run: Path, log: Path,
                                                           tmp_path: Path, capsys) -> None:
    # refused by default with the option named; skipped, the fit is the fit on the log
    # without those rows; the option without --data is refused (it describes --data)
    df = pd.read_csv(log)
    holes = df.copy()
    holes.loc[[3, 40], "Fy"] = np.nan
    holes.loc[[9], "Fz"] = 0.0
    src, kept = tmp_path / "holes.csv", tmp_path / "kept.csv"
    holes.to_csv(src, index=False)
    df.drop(index=[3, 9, 40]).to_csv(kept, index=False)
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    base = ["fusion-fit", str(small_run), "--quiet", *_GRID, "--data"]
    assert main([*base, str(src), "--out", str(b)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "row 4, column 'Fy'" in err[0] and "--invalid-rows skip" in err[0]
    assert not b.exists()
    assert main([*base, str(src), "--out", str(b), "--invalid-rows", "skip"]) == 0
    assert "3 rows of" in capsys.readouterr().err
    assert main([*base, str(kept), "--out", str(a)]) == 0
    fa, fb = json.loads(a.read_text()), json.loads(b.read_text())
    assert fa["rows"] == fb["rows"] == len(df) - 3 and fa["scores"] == fb["scores"]
    assert main(["fusion-fit", str(small_run), "--out", str(tmp_path / "c.json"),
                 "--invalid-rows", "skip"]) == 2
    assert "--invalid-rows" in capsys.readouterr().err


def test_a_log_with_a_column_per_wheel_gives_the_long_logs_estimates(
        small_run: Path, log: Path, tmp_path: Path, capsys) -> None:
    # a vehicle logger's layout (an instant a row, SR_FL ... Fz_RR) read with its pattern and
    # its own names gives the row-per-tire log's output frame exactly, in chunks too; read
    # without the pattern it is refused in one line that names it, with nothing written
    df = pd.read_csv(log)
    wheels = ("FL", "FR", "RL", "RR")
    assert (df["wheel"].to_numpy().reshape(-1, 4) == wheels).all()  # an instant's wheels
    wide = df.iloc[0::4][["run_id", "t"]].reset_index(drop=True)
    own = {"kappa": "SR", "alpha": "SA"}
    for j, w in enumerate(wheels):
        part = df.iloc[j::4].reset_index(drop=True)
        for c in ("kappa", "alpha", "Fz", "Fx", "Fy", "Mz", "mu"):
            wide[f"{own.get(c, c)}_{w}"] = part[c]
    path = tmp_path / "wide.csv"
    wide.to_csv(path, index=False)
    want, got = tmp_path / "long-est.csv", tmp_path / "wide-est.csv"
    assert main(["estimate", str(small_run), "--data", str(log), "--out", str(want),
                 "--quiet", "--chunk-rows", "404"]) == 0
    assert main(["estimate", str(small_run), "--data", str(path), "--out", str(got),
                 "--quiet", "--chunk-rows", "101", "--wheel-columns", "{name}_{wheel}",
                 "--columns", "kappa=SR,alpha=SA"]) == 0
    pd.testing.assert_frame_equal(pd.read_csv(got), pd.read_csv(want))
    # the fusion fit reads it so too: every setting's scores those of the long log
    fits = []
    for data, flags in ((log, []), (path, ["--wheel-columns", "{name}_{wheel}", "--columns",
                                           "kappa=SR,alpha=SA"])):
        fits.append(tmp_path / f"fit-{data.stem}.json")
        assert main(["fusion-fit", str(small_run), "--out", str(fits[-1]), "--data",
                     str(data), "--quiet", *_GRID, *flags]) == 0
    a, b = (json.loads(f.read_text()) for f in fits)
    assert a["scores"] == b["scores"] and a["best"] == b["best"] and a["rows"] == b["rows"]
    capsys.readouterr()
    refused = tmp_path / "refused.csv"
    assert main(["estimate", str(small_run), "--data", str(path), "--out", str(refused),
                 "--quiet", "--columns", "kappa=SR,alpha=SA"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "has a column per wheel (SR_FL, SR_FR, SR_RL, SR_RR); read it " \
        "so with --wheel-columns '{name}_{wheel}'" in err[0], err
    assert not refused.exists()


def test_runs_one_after_another_without_run_ids_are_refused_by_both_commands(
        small_run: Path, log: Path, tmp_path: Path, capsys) -> None:
    # two runs, each from its own t = 0, with the run ids dropped: rfe estimate refused them
    # before (sort the log), rfe fusion-fit --data sorted them into one interleaved road; both
    # now refuse in one line that names the run ids, and write nothing
    df = pd.read_csv(log)
    starts = df.groupby("run_id")["t"].min()
    assert len(starts) == 2 and (starts < 0.1).all()
    path = tmp_path / "no-ids.csv"
    df.drop(columns=["run_id"]).to_csv(path, index=False)
    for argv, out in ((["estimate", str(small_run), "--data", str(path), "--quiet"],
                       tmp_path / "est.csv"),
                      (["fusion-fit", str(small_run), "--data", str(path), "--quiet", *_GRID],
                       tmp_path / "fit.json")):
        capsys.readouterr()
        assert main([*argv, "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "go back in time (column 't') at 1 place(s)" in err[0] \
            and "needs a run_id column" in err[0], err
        assert not out.exists()


def test_rows_without_a_reference_friction_are_estimated_and_not_scored(
        small_run: Path, log: Path, tmp_path: Path, capsys) -> None:
    # a reference measured now and then: until stop 55 the log was refused at its first gap
    # with the hint to skip such rows, which would have left them unestimated
    full, gaps = tmp_path / "full.parquet", tmp_path / "gaps.parquet"
    rows = pd.read_csv(log)
    rows.loc[rows.index % 3 == 0, "mu"] = np.nan
    holes = tmp_path / "holes.csv"
    rows.to_csv(holes, index=False)
    summ = tmp_path / "s.json"
    assert main(["estimate", str(small_run), "--data", str(log), "--out", str(full),
                 "--quiet"]) == 0
    capsys.readouterr()
    assert main(["estimate", str(small_run), "--data", str(holes), "--out", str(gaps),
                 "--summary", str(summ), "--quiet"]) == 0
    known = rows["mu"].notna().to_numpy()
    assert f"against the log's mu (its {known.sum():,} rows with one): per sample MAE" in \
        capsys.readouterr().out
    a, b = pd.read_parquet(full), pd.read_parquet(gaps)
    assert a[list(COLUMNS)].equals(b[list(COLUMNS)]) and b["mu"].isna().sum() == (~known).sum()
    s = json.loads(summ.read_text())
    assert s["rows"] == len(rows) and s["rows_scored"] == known.sum()
    mae = np.abs(a["mu_mean"] - a["mu"])[known].mean()
    assert s["mae"] == pytest.approx(mae, rel=1e-12)
    # a log to evaluate on still needs its friction on every row (rfe train reads gaps as
    # unlabelled rows: tests/rfe_pyro/cli/test_cli_train.py)
    assert main(["evaluate", str(small_run), "--data", str(holes), "--out",
                 str(tmp_path / "ev")]) == 2
    err = capsys.readouterr().err
    assert "column 'mu': value nan is not a finite number; evaluating needs the friction" in err
    assert not (tmp_path / "ev").exists()
