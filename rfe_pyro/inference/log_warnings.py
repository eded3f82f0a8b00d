"""What an estimated log's summary warns of: the judgement of every field check in one place,
so that ``rfe estimate``'s lines, its ``--summary`` and the benchmarks say the same.

:func:`log_warnings` takes :meth:`EstimateSummary.to_dict`'s figures (and the run's training
states) and returns one :class:`LogWarning` per check that fired, in the order ``rfe
estimate`` prints them; each has a ``kind`` a script can test for."""

from __future__ import annotations

import shlex
from dataclasses import dataclass

import pandas as pd
from torch import nn

from rfe_pyro.data.state_range import StateRange, load_unit_hint
from rfe_pyro.inference.estimate import (
    CONSTANT_LOAD_ROWS,
    CONSTANT_LOAD_SD,
    MISFIT_Z,
    estimate_rows,
)

__all__ = ["LogWarning", "log_warnings", "run_baseline", "alike_text", "unmapped_warning",
           "WARNING_KINDS",
           "BELOW_ZERO_WARN_SHARE", "MISFIT_WARN_SHARE", "BEYOND_WARN_SHARE",
           "ZERO_FORCE_WARN_SHARE",
           "TRAINING_WARN_SHARE"]

# Each share below is where a count turns from a note into a warning: under it the count is
# what a clean log of the run's own kind shows, and a warning on every ordinary log would
# teach users to skip warnings (`python benchmarks/field_checks.py RUN ...` measures them).
#: medians below zero (mu_q50 < 0): the demo's runs (seeds 0 and 1) on their own test and
#: training rows 0-0.11 %, on the trailer campaign's (roads down to 0.1) 0.12-0.35 %; the
#: tests' short paper-recipe fit on its own simulated log 1.0 %, on that log's forces cut to
#: a fifth (a road below the training's range) 5.8 %
BELOW_ZERO_WARN_SHARE = 0.02
#: rows whose forces the model does not explain (force_z > MISFIT_Z): the demo's runs (seeds 0
#: and 1) on their own test and training rows 0.11-0.21 %; a second tire's, 33 % softer and
#: rounder, 1.7-3.1 %; the trailer campaign's 1.4-3.5 %; a static load 1.4-1.9 % (at the
#: median alone, seed 0: 0.25 / 0.24, 2.7 / 4.4 and 9.2 / 6.3 %; a short paper-recipe fit's
#: guide 1.4 % on its model's own draws)
MISFIT_WARN_SHARE = 0.01
#: rows beyond the run's training states: a simulated test split of other maneuvers has
#: 0.1-0.3 % beyond, by load noise at the box's edges
BEYOND_WARN_SHARE = 0.01

#: rows with an observed force of exactly 0: a simulated or logged force has noise in its
#: last digits (none of the demo's 66,332 rows; a quantized log of 1 N steps at most a few)
ZERO_FORCE_WARN_SHARE = 0.01

#: scored rows that are training rows (:mod:`rfe_pyro.data.row_keys`): a log cut from the
#: training file has them all, a log of other maneuvers none (the demo's test split); a
#: coarsely quantized log may repeat a few exactly (a standstill's zeros)
TRAINING_WARN_SHARE = 0.01

#: what a run without a baseline is compared with: one trained before stop 52 (no
#: ``field_baseline``) whose training file is not found to measure it on
_DEMO_MISFIT = "the demo's run on its own test rows 0.14 %"

#: every kind :func:`log_warnings` can return, in its order
WARNING_KINDS = ("unmapped_columns", "zero_force", "below_zero", "misfit", "constant_load",
                 "invalid", "alike_names", "training_rows", "beyond_training", "no_states")


@dataclass(frozen=True)
class LogWarning:
    """One check that fired: ``kind`` (one of :data:`WARNING_KINDS`), ``level`` ("warning"
    or "note": a note tells, a warning says the estimates need another look) and ``text``,
    one line without the level."""

    kind: str
    level: str
    text: str

    def line(self) -> str:
        return f"{self.level}: {self.text}"


def _share(n: int, s: dict, plural: str, singular: str) -> str:
    """``"12 rows (0.1 %) have"``, or ``"1 row (0.0 %) has"``."""
    return (f"{n:,} {'row' if n == 1 else 'rows'} ({100 * n / s['rows']:.1f} %) "
            f"{singular if n == 1 else plural}")


def run_baseline(model: nn.Module, guide: nn.Module, rows: pd.DataFrame,
                 observe: tuple[str, ...]) -> dict:
    """What the counted checks find on ``rows`` the run held out of its training (its
    validation runs: a clean log of its own kind), the share of rows with a force it does
    not explain and with a median friction below 0; ``rfe train`` records it in the run's
    history (``field_baseline``) and :func:`log_warnings` quotes it beside a log's count."""
    model.eval()
    guide.eval()
    out, _ = estimate_rows(model, guide, rows, observe)
    return {"rows": len(out), "misfit_share": float((out["force_z"] > MISFIT_Z).mean()),
            "below_zero_share": float((out["mu_q50"] < 0).mean())}


def _baseline_text(baseline: dict | None, key: str) -> str | None:
    if baseline is None or key not in baseline:
        return None
    return f"this run on its own validation rows {100 * baseline[key]:.2f} %"


def log_warnings(s: dict, states: StateRange | None, run: str = "the run",
                 baseline: dict | None = None) -> list[LogWarning]:
    """The warnings of an estimated log's summary ``s`` (``EstimateSummary.to_dict()``);
    ``states`` the run's training states (None: the run cannot say them), ``run`` its name
    in the lines, ``baseline`` its :func:`run_baseline`
    (:func:`~rfe_pyro.inference.workflow.run_field_baseline`; None where the run has none,
    and the lines quote the demo's run)."""
    out = []
    if unmapped := s.get("unmapped_columns"):
        out.append(unmapped_warning(unmapped))
    if zero := s.get("zero_force"):
        n = max(zero.values())
        if n >= ZERO_FORCE_WARN_SHARE * s["rows"]:
            each = ", ".join(f"{c} on {v:,}" for c, v in zero.items())
            out.append(LogWarning("zero_force", "warning", (
                f"{_share(n, s, 'have', 'has')} an observed force of exactly 0 ({each}), which "
                "no measured force is: a channel the logger fills with 0 where it is not "
                "logged, or a vehicle standing still; the model reads 0 as a measured force, "
                "and its forces at zero slip change with friction (the tire's offsets), so "
                "such rows get confident estimates that are not the road's (the demo's run: "
                "0.83, sd 0.16, on a road of 0.2): leave them out of the log")))
    if n := s["rows_below_zero"]:
        level = "warning" if n >= BELOW_ZERO_WARN_SHARE * s["rows"] else "note"
        own = _baseline_text(baseline, "below_zero_share")
        out.append(LogWarning("below_zero", level, (
            f"{_share(n, s, 'have', 'has')} a median friction below 0 (mu_q50 < 0"
            f"{'; ' + own if own else ''}), which "
            "no road has: the estimator's own error there, or forces that no friction it "
            "learned explains (a road below its training's range, another tire, a log that is "
            "wrong); read them as a flag, not a friction")))
    if (n := s["rows_misfit"]) and n >= MISFIT_WARN_SHARE * s["rows"]:
        out.append(LogWarning("misfit", "warning", (
            f"{_share(n, s, 'have', 'has')} a force that the run's tire model does not "
            f"explain at any friction the estimate finds plausible (|z| > {MISFIT_Z:g} under "
            "its own likelihood at the estimate's 5, 50 and 95 % quantiles, column force_z; "
            f"{_baseline_text(baseline, 'misfit_share') or _DEMO_MISFIT}): another tire, a "
            "faulty sensor or states beyond the training; their estimates are the model's, "
            "not the road's")))
    if n := s["rows_constant_load"]:
        out.append(LogWarning("constant_load", "warning", (
            f"{_share(n, s, 'belong', 'belongs')} to wheels whose load Fz does not change "
            f"(relative sd below {100 * CONSTANT_LOAD_SD:g} % over {CONSTANT_LOAD_ROWS} rows "
            "or more): a static load? Friction is read from the forces against the load, and "
            "a load that does not follow the weight transfer biases it (a simulated log with "
            "each wheel's median load: MAE 0.130 against 0.079); log the measured load")))
    if n := s.get("rows_invalid"):
        faults = ", ".join(f"{k} {v:,}" for k, v in s["invalid"].items())
        out.append(LogWarning("invalid", "warning", (
            f"{_share(n, s, 'had', 'had')} values no estimate can use ({faults}) and "
            f"{'was' if n == 1 else 'were'} written with NaN estimates and valid False; "
            + ("the filter fused the others" if n < s["rows"] else
               "no row of the log could be estimated"))))
    if alike := s.get("alike_names"):
        out.append(_alike(alike))
    if n := s.get("rows_training"):
        out.append(_training_rows(n, s, run))
    out.extend(_beyond(s, states, run))
    return out


#: what an estimate misses without each optional column
_WITHOUT = {"t": "without t the fusion takes the rows at its nominal rate",
            "wheel": "without wheel or run_id it fuses their rows as one sequence",
            "run_id": "without wheel or run_id it fuses their rows as one sequence",
            "mu": "without mu nothing is scored"}


def unmapped_warning(found: dict[str, str]) -> LogWarning:
    """Optional columns the log has under other names (``EstimateSummary``'s
    ``unmapped_columns``), with the mapping that reads them."""
    said = ", ".join(f"{v!r} for {k}" for k, v in found.items())
    spec = ",".join(f"{k}={v}" for k, v in found.items())
    effects = "; ".join(dict.fromkeys(_WITHOUT[k] for k in found))
    return LogWarning("unmapped_columns", "warning", (
        f"the log's columns {said} look like the schema's and were not read as them ({effects}"
        f"): map them with --columns {shlex.quote(spec)} (in Python: columns={found!r}), or "
        "rename them in the log"))


#: groups of alike names a line spells out (the summary lists them all)
_ALIKE_SHOWN = 3


def alike_text(groups: list[dict[str, list]], done: str = "is filtered") -> str:
    """Groups of names written more than one way (:func:`~rfe_pyro.inference.estimate.
    alike_names`) in one sentence with its fix: ``"4 names are written more than one way,
    differing only in case or spaces (wheel 'FL' / 'fl' in run_id 10; ...): each way
    {done} as a sequence of its own, ..."``."""
    def group(g: dict[str, list]) -> str:
        differ = [f"{c} " + " / ".join(repr(v) for v in names)
                  for c, names in g.items() if len(names) > 1]
        same = [f"{c} {names[0]!r}" for c, names in g.items() if len(names) == 1]
        return ", ".join(differ) + (f" in {', '.join(same)}" if same else "")

    shown = "; ".join(group(g) for g in groups[:_ALIKE_SHOWN])
    more = (f"; and {len(groups) - _ALIKE_SHOWN} more"
            if len(groups) > _ALIKE_SHOWN else "")
    columns = sorted({c for g in groups for c, names in g.items() if len(names) > 1})
    n = len(groups)
    return (f"{n} {'name is' if n == 1 else 'names are'} written more than one way, differing "
            f"only in case or spaces ({shown}{more}): each way {done} as a sequence of its "
            f"own, on part of the samples; write each {' and '.join(columns)} one way "
            "throughout the log"
            + (" (or fuse per vehicle: --fuse vehicle)" if columns == ["wheel"] else ""))


def _alike(groups: list[dict[str, list]]) -> LogWarning:
    """Sequences named alike but for case or spaces (``EstimateSummary``'s ``alike_names``)."""
    return LogWarning("alike_names", "warning", alike_text(groups))


def _training_rows(n: int, s: dict, run: str) -> LogWarning:
    """Rows of the run's own training file among the log's (a warning where they are
    :data:`TRAINING_WARN_SHARE` of the rows the log's ``mu`` scores: a score on them is no
    held-out figure)."""
    scored = s.get("rows_scored_training", 0)
    level = "warning" if scored >= TRAINING_WARN_SHARE * s.get("rows_scored", 0) else "note"
    text = (f"{_share(n, s, 'are', 'is')} {'a row' if n == 1 else 'rows'} of the training "
            f"file of {run} (the same slips, load and forces: its training and validation "
            "runs)")
    if scored:
        return LogWarning("training_rows", level, text + (
            f", {scored:,} of them scored against the log's mu: those scores are on data it "
            "was fitted and tuned on, no held-out figure; score logs it has not seen"))
    return LogWarning("training_rows", "note", text + ": their estimates are fits to data it "
                      "was fitted and tuned on")


def _beyond(s: dict, states: StateRange | None, run: str) -> list[LogWarning]:
    """The rows beyond the run's training states (what lies beyond, and what the log's loads
    suggest), or a note that the run cannot tell."""
    if states is None:
        return [LogWarning("no_states", "note", (
            f"{run} records no training states and its training file is not found: rows "
            "beyond them are not flagged (retrain it to record them)"))]
    if not (n := s["rows_beyond_training"]):
        return []
    ways = ", ".join(f"{way} {k:,}" for way, k in s["beyond_training"].items() if k)
    hint = load_unit_hint(s["load_median"], states)
    level = "warning" if hint or n >= BEYOND_WARN_SHARE * s["rows"] else "note"
    text = (f"{_share(n, s, 'lie', 'lies')} beyond the states the estimator was trained "
            f"and checked on ({states.describe()}; beyond: {ways}; column beyond_training): "
            "its estimates there are extrapolations")
    return [LogWarning("beyond_training", level, text + (f"; {hint}" if hint else ""))]
