"""Markdown reports from metrics dicts (Table II layout of the paper, plus references)."""

from __future__ import annotations

from collections.abc import Mapping

from rfe_pyro.data.state_range import StateRange
from rfe_pyro.inference.envelope_check import check_envelope

__all__ = ["table_ii", "methods_table", "render_report", "render_results",
           "render_evaluation_section", "PAPER_TABLE_II",
           "trailer_bins", "trailer_section", "PAPER_TRAILER_ERROR", "training_rows_text",
           "few_scored_text"]

#: The paper's Table II (simulation, share of ground truth inside the interval).
PAPER_TABLE_II = {
    "68": {"mu": (0.9688, 0.9393), "Fx": (0.9851, 0.9784), "Fy": (0.9722, 0.9827)},
    "95": {"mu": (0.9897, 0.9666), "Fx": (0.9930, 0.9891), "Fy": (0.9872, 0.9912)},
    "99": {"mu": (0.9937, 0.9752), "Fx": (0.9945, 0.9915), "Fy": (0.9898, 0.9933)},
}


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.2f} %"


def table_ii(m: Mapping, with_paper: bool = False) -> str:
    """Coverage of mu, Fx, Fy at 68/95/99 % on train and test, as the paper's Table II."""
    forces = [f for f in ("Fx", "Fy", "Mz") if f in m.get("test", {})]
    head = ["interval", "mu train", "mu test"] + [f"{f} {s}" for f in forces
                                                  for s in ("train", "test")]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for lv in ("68", "95", "99"):
        row = [f"{lv} %"]
        for q in ("mu", *forces):
            for split in ("train", "test"):
                row.append(_pct(m.get(split, {}).get(q, {}).get("coverage", {}).get(lv)))
        lines.append("| " + " | ".join(row) + " |")
        if with_paper:
            p = PAPER_TABLE_II[lv]
            prow = [f"paper {lv} %"] + [_pct(v) for q in ("mu", *forces) if q in p
                                        for v in p[q]]
            lines.append("| " + " | ".join(prow) + " |")
    return "\n".join(lines)


def methods_table(m: Mapping) -> str:
    """MSLL, MAE, RMSE, CRPS and coverage of mu on the test rows, for every method."""
    rows = [("amortized VI (ours)", m["test"]["mu"])]
    for key, name in (("oracle", "oracle, noisy inputs (fair target)"),
                      ("oracle_clean", "oracle, noise-free states"),
                      ("grid", "discrete Bayes, 10 hypotheses (eq. 2)"),
                      ("deterministic", "deterministic MLP (L2)")):
        if key in m:
            rows.append((name, m[key]["mu"]))
    o = m.get("oracle", {}).get("mu")

    def f(x: float | None, p: int = 3) -> str:
        return "-" if x is None else f"{x:.{p}f}"

    lines = ["| method | MSLL | gap to oracle | MAE | RMSE | CRPS | 68 % | 95 % | 99 % |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, r in rows:
        cov = r.get("coverage", {})
        gap = f(r["msll"] - o["msll"]) if (o and "msll" in r) else "-"
        lines.append(f"| {name} | {f(r.get('msll'))} | {gap} | {f(r['mae'])} | "
                     f"{f(r['rmse'])} | {f(r.get('crps'))} | {_pct(cov.get('68'))} | "
                     f"{_pct(cov.get('95'))} | {_pct(cov.get('99'))} |")
    return "\n".join(lines)


def spread_lines(m: Mapping) -> list[str]:
    """A sentence giving each method's test coverage spread over the test runs (run
    bootstrap), so that a coverage's distance from nominal can be read against it."""
    cells, runs = [], None
    for key, name in (("test", "amortized VI"), ("oracle", "noisy-input oracle")):
        sp = m.get(key, {}).get("mu", {}).get("coverage_spread")
        if sp:
            runs = sp["runs"]
            cells.append(f"{name} sd " + " / ".join(f"{sp[lv]['sd']:.1f}"
                                                    for lv in ("68", "95", "99"))
                         + ", the 68 % coverage's 95 % interval "
                         + "-".join(f"{v:.1f}" for v in sp["68"]["interval"]) + " %")
    if not cells:
        return []
    return [f"Test coverage's spread over the {runs} test runs (a bootstrap of the runs, whose "
            "rows share their friction; points at 68 / 95 / 99 %): " + "; ".join(cells)
            + ".", ""]


def data_table(files: Mapping) -> list[str]:
    """Markdown lines naming each data file scored, with its SHA-256."""
    if not files:
        return []
    return ["## Data", "", "| role | file (relative to the run) | bytes | SHA-256 |",
            "|---|---|---|---|",
            *[f"| {role} | `{e.get('relative_to_run', e['path'])}` | {e['bytes']:,} | "
              f"`{e['sha256']}` |"
              for role, e in files.items()], ""]


def convergence_warnings(m: Mapping) -> list[str]:
    """One bold line per fit of the run (the training, the guide's refit) that its
    validation curve judged unconverged, and one when the training's envelope check failed
    (:func:`~rfe_pyro.inference.envelope_check.check_envelope`): figures of an unfinished
    fit never pose as results."""
    out = [f"**Warning: {what} did not converge ({conv.get('reason')}); these figures are "
           "not those of a finished fit.**"
           for what, conv in (("the training", m.get("training")),
                              ("the guide's refit", m.get("guide_refit")))
           if conv and not conv.get("converged")]
    if m.get("envelope_check"):
        passed, message = check_envelope(m["envelope_check"])
        if not passed:
            out.append(f"**Warning: {message}.**")
    if m.get("training_rows_scored"):
        out.append(f"**Warning: {training_rows_text(m['training_rows_scored'])}.**")
    if m.get("few_scored"):
        out.append(f"**Warning: {few_scored_text(m['few_scored'])}.**")
    return out


def few_scored_text(few: Mapping) -> str:
    """The warning of an evaluation on few runs (metrics' ``few_scored``)."""
    n, runs = few["rows"], few["runs"]
    source = (f"{runs} run{'' if runs == 1 else 's'}" if runs is not None
              else "a table without run ids")
    return (f"only {n:,} row{'' if n == 1 else 's'} of {source} were scored: a run's rows "
            "share its road and maneuver, so these figures say little of another run "
            "(coverage moves by whole rows and runs); score more runs")


def training_rows_text(seen: Mapping) -> str:
    """The warning of an evaluation that scores rows its run was trained on
    (metrics' ``training_rows_scored``)."""
    return (f"{seen['rows']:,} of the scored rows ({100 * seen['share']:.1f} %) are rows the "
            "run was trained on, so these are not held-out figures; score rows it was not "
            "trained on (--data)")


def population_fit_clause(cal: Mapping, *, rows: bool = False) -> str:
    """What a prior's population weight was fitted to, from history.json's
    ``prior_calibration`` ``cal``: the one wording of the report and of ``rfe train``'s line
    (``rows``: with the number of labelled rows it saw)."""
    why = [f"{cal['rows']:,} rows"] if rows and "rows" in cal else []
    if cal.get("fit", "held_out") != "held_out":
        why.append(f"{cal.get('folds')} folds of {cal.get('grouped_by', 'runs')}"
                   + (" at the run's learning rates" if cal.get("fold_rates") == "schedule"
                      else ""))
        how = "every run's labels out of fold"
    else:
        how = "the held-out runs' labels"
    why += [cal["rule"]] if cal.get("rule") else []
    return how + (f" ({'; '.join(why)})" if why else "")


def prior_lines(m: Mapping) -> list[str]:
    """How the prior's population weight was fitted, for a run whose prior has one
    (history.json's ``prior_calibration``); nothing for any other run."""
    cal = m.get("prior_calibration")
    if not cal:
        return []
    return [f"Prior: the learned p(mu | state) mixed with the population prior by "
            f"w = {cal['population_weight']:.3f}, fitted to {population_fit_clause(cal)}.", ""]


def beyond_lines(m: Mapping) -> list[str]:
    """The test rows beyond the run's training states and the coverage there, against the
    rest (metrics' ``beyond_training``); nothing for a run that records no states."""
    b = m.get("beyond_training")
    if not b:
        return []
    box = StateRange.from_dict(b["states"]).describe()
    if not b["rows"]:
        return [f"None of the {b['within']['rows']:,} test rows lies beyond the run's "
                f"training states ({box}).", ""]

    def cov(part: Mapping) -> str:
        return (" / ".join(f"{100 * part['coverage'][k]:.1f}" for k in ("68", "95", "99"))
                + f" % (MAE {part['mae']:.3f})")

    within = f" against {cov(b['within'])} within" if "within" in b else ""
    return [f"Beyond the run's training states ({box}): {b['rows']:,} test rows "
            f"({100 * b['share']:.1f} %), whose coverage 68 / 95 / 99 is {cov(b['beyond'])}"
            f"{within}: the estimates there are extrapolations.", ""]


def render_report(m: Mapping, title: str, figures: list[str]) -> str:
    warn = convergence_warnings(m)
    warn = [*warn, ""] if warn else []
    parts = [f"# {title}", "", *warn, "## Coverage (the paper's Table II layout)", "",
             "Share of ground truth inside the central interval: mu under the amortized "
             "posterior q(mu | F, state); each force (measured) under the tire model "
             "p(F | mu_GT, state).", "", table_ii(m, with_paper=True), "",
             "## Friction estimates against the references (test rows)", "",
             methods_table(m), "", *spread_lines(m),
             "MSLL: mean -log density of mu_GT (paper eq. 7; lower is better). Discrete "
             "Bayes spreads each hypothesis' mass over its bin for the log score.", "",
             *prior_lines(m), *beyond_lines(m)]
    cfg = m.get("config", {})
    if "oracle" in m:
        rng = cfg.get("oracle_prior_range")
        strict = cfg.get("mu_mode") == "continuous"
        parts += [f"Oracle prior: uniform on {rng}. " + (
            "This is the data's own prior, so no estimator can beat the noisy-input oracle's "
            "expected log loss." if strict else
            "The data use the paper's 10 discrete levels, so the oracle is a reference, not "
            "a strict bound."), ""]
    if "oracle_note" in m:
        parts += [f"No oracle: {m['oracle_note']}.", ""]
    parts += [f"Rows scored per split: at most {cfg.get('max_rows')} (seeded subset).", ""]
    parts += data_table(m.get("data", {}))
    parts += ["## Figures", ""] + [f"![{f}]({f})" for f in figures] + [""]
    return "\n".join(parts)


def render_results(m: Mapping, command: str, eval_dir, figures: list[str] | None = None) -> str:
    """The demo's section of docs/results.md: our numbers next to the paper's Table II, and
    the targets."""
    test = m["test"]["mu"]
    cov = test.get("coverage", {})
    lines = ["## One run of the default configuration (`rfe demo`)", "",
             f"Written by `{command}`.", "",
             "### Coverage next to the paper's Table II", "", table_ii(m, with_paper=True), "",
             "### Against the references (test rows)", "", methods_table(m), "",
             *spread_lines(m),
             "### Targets", "", "| target | value | met |", "|---|---|---|"]
    for lv in ("68", "95", "99"):
        c = cov.get(lv)
        lines.append(f"| test mu coverage {lv} % within 3 points | {100 * c:.1f} % | "
                     f"{'yes' if abs(c - int(lv) / 100) <= 0.03 else 'no'} |")
    if "oracle" in m:
        gap = m["gap_to_oracle"]["vi"]["msll"]
        lines.append(f"| MSLL within 0.1 nats of the noisy-input oracle | gap {gap:.3f} nats | "
                     f"{'yes' if gap <= 0.1 else 'no'} |")
    if "deterministic" in m:
        a, b = test["mae"], m["deterministic"]["mu"]["mae"]
        lines.append(f"| MAE below the deterministic baseline | {a:.3f} vs {b:.3f} | "
                     f"{'yes' if a < b else 'no'} |")
    lines += ["", *_misses(m), f"The full report: `{eval_dir}/report.md` (not committed).", ""]
    if figures:
        lines += ["### Figures", ""] + [f"![{f}]({f})" for f in figures] + [""]
    return "\n".join(lines)


def render_evaluation_section(m: Mapping, section: str, command: str, eval_dir,
                              figures: list[str]) -> str:
    """One evaluation's section of docs/results.md: headline figures, the trailer
    campaign's per-bin table beside the paper's claims when the data is one, the figures."""
    import pandas as pd

    title = ("Tire-trailer field test, simulated (paper Sec. IV-B, Figs. 7-9)"
             if section == "trailer" else f"Evaluation: {section}")
    t = m["test"]["mu"]
    cov = " / ".join(f"{100 * t['coverage'][k]:.1f}" for k in ("68", "95", "99"))
    lines = [f"## {title}", "", f"Written by `{command}`; the full report is "
             f"`{eval_dir}/report.md` (not committed).", "",
             "| test mu | MAE | MSLL | CRPS | coverage 68 / 95 / 99 % |", "|---|---|---|---|---|",
             f"| amortized VI | {t['mae']:.4f} | {t['msll']:.3f} | {t['crps']:.4f} | {cov} |",
             ""]
    if "trailer_bins" in m:
        body = trailer_section(pd.DataFrame(m["trailer_bins"])).strip().splitlines()
        lines += body[2:] + [""]  # its own heading and blank line replaced by ours
    lines += [f"![{f}]({f})" for f in figures] + [""]
    return "\n".join(lines)


def _misses(m: Mapping) -> list[str]:
    """What a missed target means and where its measured causes are (the study and the
    reference sections of the same page, and ``rfe reference``)."""
    out = []
    cov = m["test"]["mu"].get("coverage", {})
    if any(abs(cov[lv] - int(lv) / 100) > 0.03 for lv in cov):
        out.append(
            "**Coverage.** An interval is more than 3 points off nominal: the posterior's "
            "width or shape is off on these rows. The ablation study on this page measures "
            "how each guide family, objective, decoder and prior moves coverage, and "
            "`rfe reference` tells whether q or the model's own posterior is off.")
    gap = m.get("gap_to_oracle", {}).get("vi", {}).get("msll")
    if gap is not None and gap > 0.1:
        out.append(
            f"**MSLL.** The amortized posterior is {gap:.2f} nats per row above the "
            "noisy-input oracle. The gap has two parts, the learned model's own exact "
            "posterior against the oracle's and q against that posterior (`rfe reference`, "
            "quadrature); the ablation study on this page gives both for every "
            "configuration.")
    det = m.get("deterministic", {}).get("mu", {}).get("mae")
    if det is not None and m["test"]["mu"]["mae"] >= det:
        o = m.get("oracle", {}).get("mu", {}).get("mae")
        extra = (f" It also beats the oracle's {o:.3f}." if o is not None and det < o else "")
        out.append(
            f"**MAE.** The L2 baseline's MAE is {det:.3f}.{extra} It regresses mu on the "
            "whole measurement, and the loads carry the vehicle's accelerations, which only a "
            "high-friction road allows: information outside the single-tire likelihood that "
            "the Bayesian model (and the oracle, with its flat prior) ignores. A learned prior "
            "p(mu | state) (`--prior state`) puts it into the model; its row in the study "
            "shows whether it carries over to the held-out maneuvers.")
    return [x for p in out for x in (p, "")]


#: slip bins of the trailer report (|kappa| edges; the slip angles are the runs' own)
TRAILER_KAPPA_EDGES = (0.0, 1e-3, 0.01, 0.03, 0.1, 1.0)
#: the paper's field-test figures (Sec. IV-B): mean |error| under 0.02, MSLL below 0
PAPER_TRAILER_ERROR = 0.02


def trailer_bins(table, train_mean: float, train_sd: float):
    """Fig. 8's numbers per (|kappa| bin, |alpha| level): rows, mean |error|, mean sd and
    MSLL (standardized: -log q(mu_GT) minus the trivial Gaussian's at the training mean and
    sd, so below 0 beats predicting the training distribution)."""
    import numpy as np
    import pandas as pd

    from rfe_pyro.evaluation.metrics import gaussian_nll

    y = table["mu"].to_numpy()
    edges = TRAILER_KAPPA_EDGES
    kb = pd.cut(table["kappa"].abs(), edges, include_lowest=True,
                labels=[f"{lo:g}-{hi:g}" for lo, hi in zip(edges[:-1], edges[1:], strict=True)])
    ab = np.round(np.rad2deg(table["alpha_true" if "alpha_true" in table else "alpha"]
                             .abs()), 1)
    frame = pd.DataFrame({
        "kappa_bin": kb.astype(str), "alpha_deg": ab,
        "err": np.abs(table["mu_loc"].to_numpy() - y), "sd": table["mu_scale"].to_numpy(),
        "msll": table["mu_nll"].to_numpy() - gaussian_nll(y, train_mean, train_sd)})
    g = frame.groupby(["kappa_bin", "alpha_deg"], observed=True)
    out = g.agg(rows=("err", "size"), mean_abs_error=("err", "mean"), mean_sd=("sd", "mean"),
                msll=("msll", "mean")).reset_index()
    return out[out["rows"] >= 20]


def trailer_section(bins) -> str:
    """The trailer report's section: per-bin error and MSLL beside the paper's claims."""
    lines = ["", "## Tire-trailer field test (simulated; paper Sec. IV-B, Figs. 7-9)", "",
             f"The paper reports a mean |error| under {PAPER_TRAILER_ERROR} and MSLL below 0 "
             "in every slip bin of its field test. Ours, per |kappa| bin and slip angle "
             "(bins with at least 20 test rows):", "",
             f"- bins with mean |error| < {PAPER_TRAILER_ERROR}: "
             f"{int((bins.mean_abs_error < PAPER_TRAILER_ERROR).sum())} of {len(bins)}; "
             f"worst {bins.mean_abs_error.max():.3f}",
             f"- bins with MSLL < 0: {int((bins.msll < 0).sum())} of {len(bins)}; worst "
             f"{bins.msll.max():.2f}", "",
             "| abs(kappa) bin | abs(alpha) [deg] | rows | mean abs error | mean sd | MSLL |",
             "|---|---|---|---|---|---|"]
    for r in bins.itertuples():
        lines.append(f"| {r.kappa_bin} | {r.alpha_deg:g} | {r.rows} | "
                     f"{r.mean_abs_error:.4f} | {r.mean_sd:.4f} | {r.msll:.2f} |")
    return "\n".join(lines) + "\n"
