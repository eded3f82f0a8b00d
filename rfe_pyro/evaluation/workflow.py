"""Score a saved run: find its data (by the run's record or a given path), evaluate it
against the references, and write the evaluation folder."""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from rfe_pyro.data.jsonio import json_dumps
from rfe_pyro.inference.runs import LoadedRun
from rfe_pyro.inference.workflow import load_run, run_state_range

__all__ = ["RunData", "run_data", "evaluate_run", "true_tire", "close_figures",
           "dataset_references", "training_records"]


@dataclass
class RunData:
    """The tables a saved run is scored on, with where they came from."""

    test: pd.DataFrame
    train: pd.DataFrame | None
    meta: dict | None
    folder: Path | None  # the dataset folder (for its copy of the simulator's tire)
    files: dict[str, dict]  # role -> {"path", "sha256", "bytes"}


def run_data(run: LoadedRun, data: str | Path | None = None, columns: dict | None = None,
             alpha_unit: str | None = None, require_mu: bool = True) -> RunData:
    """Load what ``run`` is evaluated on: by default the data it records (found from any
    working directory, refused if changed); else ``data`` (a dataset folder or one file,
    scored as test)."""
    import json

    from rfe_pyro.data.io import load_table
    from rfe_pyro.data.outputs import file_record, final_path
    from rfe_pyro.data.provenance import DATASET_FILES, resolve_data
    from rfe_pyro.data.validation import DataError

    observe = tuple(run.config["model"]["observe"])
    require = ("kappa", "alpha", "Fz", *observe, *(("mu",) if require_mu else ()))
    recorded = run.config["data"]
    columns = recorded.get("columns") if columns is None else columns
    unit = alpha_unit or recorded.get("alpha_unit", "rad")
    paths: dict[str, Path | None] = {}
    if data is None:
        for role in ("test", "train", "meta"):
            paths[role] = resolve_data(recorded, run.run_dir, role)
        if paths["test"] is None:
            raise DataError(f"{run.run_dir}: the run records no test data (it was trained on "
                            "a single file or a campaign of logs); give --data")
    elif Path(data).is_dir():
        for role, names in DATASET_FILES.items():
            paths[role] = next((Path(data) / n for n in names if (Path(data) / n).is_file()),
                               None)
        if paths["test"] is None:
            raise DataError(f"{data}: no test.parquet or test.csv in this folder")
    elif Path(data).is_file():
        paths = {"test": Path(data), "train": None, "meta": None}
    else:
        raise DataError(f"--data {data}: no such file or folder (give a dataset folder with "
                        "test.parquet or test.csv, or one .parquet or .csv file)")

    def load(p: Path) -> pd.DataFrame:
        return load_table(p, columns, require, unit)

    meta = json.loads(paths["meta"].read_text()) if paths.get("meta") else None
    # the path relative to the run stays right when run and data move together (rfe demo);
    # files resolved from the run's record were just hashed against it, so reuse that
    def record(role: str, p: Path) -> dict:
        entry = recorded.get("files", {}).get(role) if data is None else None
        rec = ({"sha256": entry["sha256"], "bytes": entry["bytes"]} if entry
               else file_record(p))
        return {"path": str(final_path(p)),  # where it will be, once rfe demo completes
                "relative_to_run": os.path.relpath(p.absolute(), run.run_dir.absolute()),
                **rec}

    files = {r: record(r, p) for r, p in paths.items() if p}
    folder = paths["test"].parent if meta is not None else None
    return RunData(load(paths["test"]), _labelled_train(paths.get("train"), columns, require,
                                                        unit), meta, folder, files)


def _labelled_train(path: Path | None, columns: dict | None, require: tuple[str, ...],
                    unit: str) -> pd.DataFrame | None:
    """The training split's rows that have ``mu``, what is scored on it (a training table
    may have rows without: unlabelled rows); None without the file or such rows."""
    from rfe_pyro.data.io import load_table

    if path is None:
        return None
    df = load_table(path, columns, require, unit, mu_gaps="mu" in require)
    if "mu" in df.columns and df["mu"].isna().any():
        df = df[df["mu"].notna()].reset_index(drop=True)
    return df if len(df) else None


def evaluate_run(run_dir: str | Path, data: RunData, config=None,
                 out_dir: str | Path | None = None, force: bool = False, references=None):
    """Score a saved run on ``data`` (test, and train when present); with the simulator's
    meta (true tire from the dataset's copy, noise model) also the references (reused from
    ``references`` where they are the scored rows': see
    :func:`~rfe_pyro.evaluation.evaluate.evaluate`). Writes
    metrics.json, report.md and the figures into ``out_dir`` (default RUN_DIR/eval),
    replacing an earlier evaluation only with ``force``. Returns (Evaluation, out, note):
    ``note`` says why there is no oracle, or is None."""
    from rfe_pyro.data.outputs import building, check_target
    from rfe_pyro.evaluation.evaluate import EvalConfig, beyond_training, evaluate
    from rfe_pyro.evaluation.report import render_report
    from rfe_pyro.plots.evaluation import (
        plot_calibration,
        plot_error_histogram,
        plot_force_bins,
        plot_slip_bins,
    )

    out = Path(out_dir) if out_dir is not None else Path(run_dir) / "eval"
    check_target(out, "evaluation", force)
    run = load_run(run_dir)
    cfg = config or EvalConfig()
    observe = tuple(run.config["model"]["observe"])
    frames = {"test": data.test} if data.train is None else {"train": data.train,
                                                             "test": data.test}
    tire = noise = None
    mu_mode = "discrete"
    note = None
    if data.meta is not None:
        noise, mu_mode = data.meta["noise"], data.meta.get("mu_mode", "discrete")
        tire, note = true_tire(data.meta, data.folder, Path(run_dir))
    elif cfg.oracle:
        note = "the data have no simulator meta.json, so the true tire and noise are unknown"
    ev = evaluate(run.model, run.guide, run.baseline, frames, observe, tire, noise, mu_mode,
                  cfg, references)
    ev.metrics["data"] = data.files
    if (seen := training_rows_scored(run, ev.rows["test"], data)) is not None:
        ev.metrics["training_rows_scored"] = seen  # scored on what it learned from
    if (few := few_scored(ev.rows["test"])) is not None:
        ev.metrics["few_scored"] = few  # figures that say little
    ev.metrics.update(training_records(run.history))
    if (states := run_state_range(run)) is not None:
        ev.metrics["beyond_training"] = beyond_training(ev.rows["test"], states)
    if note is not None:
        ev.metrics["oracle_note"] = note
    t = ev.rows["test"]
    curves = {"amortized VI": ev.metrics["test"]["mu"]["calibration_curve"]}
    for key, name in (("oracle", "oracle (noisy inputs)"), ("grid", "discrete Bayes")):
        if key in ev.metrics:
            curves[name] = ev.metrics[key]["mu"]["calibration_curve"]
    figs = {"fig4_slip_bins.png": plot_slip_bins(t),
            "fig5_force_bins.png": plot_force_bins(t, observe),
            "fig6_error_hist.png": plot_error_histogram(t),
            "fig9_tire_fit.png": _tire_fit(run.model, t, data.meta),
            "calibration.png": plot_calibration(curves)}
    extra = ""
    if (data.meta or {}).get("scenario") == "trailer":
        from rfe_pyro.evaluation.report import trailer_bins, trailer_section
        from rfe_pyro.plots import plot_coverage

        train_mu = (data.train if data.train is not None else data.test)["mu"].to_numpy()
        bins = trailer_bins(t, float(train_mu.mean()), float(train_mu.std()))
        ev.metrics["trailer_bins"] = bins.to_dict(orient="records")
        figs["fig7_slip_distribution.png"] = plot_coverage(
            data.train if data.train is not None else data.test, data.test)
        extra = trailer_section(bins)
    with building(out, "evaluation", force, command="rfe evaluate") as tmp:
        for name, fig in figs.items():
            fig.savefig(tmp / name, dpi=100)
        (tmp / "metrics.json").write_text(json_dumps(ev.metrics, indent=2) + "\n")
        title = f"Evaluation of run `{Path(run_dir).absolute().name}`"
        (tmp / "report.md").write_text(render_report(ev.metrics, title, list(figs)) + extra)
    close_figures(figs)
    return ev, out, note


def training_rows_scored(run: LoadedRun, test: pd.DataFrame, data: RunData) -> dict | None:
    """How many of the scored rows ``test`` (of ``data``'s test file) are rows the run was
    trained on (the same slips, load and forces as a row of its training file, or the file
    itself), or None where none is: an evaluation of the rows a run learned from is no
    held-out figure. Without the training file at hand, only the file itself is recognized
    (by its SHA-256)."""
    from rfe_pyro.inference.workflow import run_training_rows

    trained_on = run.config["data"].get("files", {}).get("train", {}).get("sha256")
    if data.files["test"]["sha256"] == trained_on:
        n = len(test)
    else:
        own = data.train is not None and data.files["train"]["sha256"] == trained_on
        if (trained := run_training_rows(run, data.train if own else None)) is None:
            return None
        n = int(trained.of(test).sum())
    return {"rows": n, "share": n / max(len(test), 1)} if n else None


#: fewer scored runs than this (or, without run ids, rows) and an evaluation's figures say
#: little: a run's rows share its road and maneuver, so runs are the independent units (the
#: paper-scale test split's 64 runs give its 95 % coverage a run-bootstrap sd of 1.65 points)
EVAL_MIN_RUNS = 5
EVAL_MIN_ROWS = 1000


def few_scored(test: pd.DataFrame) -> dict | None:
    """``{"rows", "runs"}`` where the scored rows ``test`` come from fewer than
    :data:`EVAL_MIN_RUNS` runs (``runs`` None without a ``run_id`` column, and then fewer
    than :data:`EVAL_MIN_ROWS` rows); None where they are enough to say something."""
    runs = int(test["run_id"].nunique()) if "run_id" in test.columns else None
    few = runs < EVAL_MIN_RUNS if runs is not None else len(test) < EVAL_MIN_ROWS
    return {"rows": len(test), "runs": runs} if few else None


def training_records(history: dict) -> dict:
    """What an evaluation's metrics.json carries from the run's history.json: the fit's and
    the refit's convergence, how the prior's population weight was fitted and the training's
    envelope check, without the timings (:data:`~rfe_pyro.inference.runs.TIMING_KEYS`: how
    long, not what), so that one seed's evaluations are the same bytes."""
    from rfe_pyro.inference.runs import without_timing

    refit = history.get("guide_fit") or {}
    records = {"training": history.get("convergence", {}),
               "guide_refit": refit.get("convergence"),
               "prior_calibration": history.get("prior_calibration"),
               "envelope_check": refit.get("envelope_check")}
    return {k: without_timing(v) for k, v in records.items() if v or k == "training"}


def _tire_fit(model, table: pd.DataFrame, meta: dict | None):
    """Fig. 9: on the trailer data the paper's surface (about 0.42) and its three loads."""
    from rfe_pyro.plots.evaluation import plot_tire_fit

    if (meta or {}).get("scenario") == "trailer":
        return plot_tire_fit(model, table, mu=0.42, loads=meta["loads_N"])
    return plot_tire_fit(model, table)


def close_figures(figs: dict) -> None:
    import matplotlib.pyplot as plt

    for fig in figs.values():
        plt.close(fig)


def true_tire(meta: dict, folder: Path | None, run_dir: Path | None):
    """(the simulator's tire, None) found by SHA-256 among the dataset's copy, the shipped
    tire and the run's (when there is a run); or (None, the reason)."""
    from rfe_pyro.physics.tir import default_tire_path, read_tir

    want = meta["tire_front"]["sha256"]
    if meta.get("tire_rear", {}).get("sha256", want) != want:
        return None, ("front and rear tires differ; the per-row oracle for two tires is not "
                      "implemented")
    cands = [default_tire_path(), *([run_dir / "tire.tir"] if run_dir is not None else [])]
    if folder is not None and meta["tire_front"].get("copy"):
        cands.insert(0, folder / meta["tire_front"]["copy"])
    for cand in cands:
        if Path(cand).is_file() and read_tir(cand).sha256 == want:
            return read_tir(cand), None
    return None, (f"the simulator's tire {meta['tire_front']['file']} (SHA-256 "
                  f"{want[:12]}...) is not in the dataset folder, the package or the run; "
                  "simulate again with this version (it copies the tire)")


def dataset_references(folder: str | Path, observe: Sequence[str], config=None):
    """The references that :func:`evaluate_run` scores any run of the simulated dataset in
    ``folder`` against (its test rows as the evaluation picks them, at ``config``'s
    settings), from the data alone: before a run exists (``rfe demo`` computes them beside
    the training). A :class:`~rfe_pyro.data.validation.DataError` where the dataset has no
    simulator meta.json or its tire is not found."""
    import json

    from rfe_pyro.data.io import load_table
    from rfe_pyro.data.validation import DataError
    from rfe_pyro.evaluation.evaluate import EvalConfig, scored_references, subset_rows

    folder = Path(folder)
    cfg = config or EvalConfig()
    try:
        meta = json.loads((folder / "meta.json").read_text())
    except (OSError, ValueError) as exc:
        raise DataError(f"{folder}: no simulator meta.json to compute references from "
                        f"({exc})") from None
    tire, note = true_tire(meta, folder, None)
    if tire is None:
        raise DataError(f"{folder}: {note}")
    test = load_table(folder / "test.parquet", require=("kappa", "alpha", "Fz", *observe, "mu"))
    rows = subset_rows(test, cfg.max_rows, cfg.seed)
    return scored_references(rows, tuple(observe), tire, meta["noise"],
                             meta.get("mu_mode", "discrete"), cfg)
