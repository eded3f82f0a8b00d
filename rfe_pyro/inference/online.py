"""Friction from samples as they come: a run's estimator in a real-time loop.

:class:`OnlineEstimator` takes a vehicle's samples one instant (or a few) at a time and
answers each at once with what ``rfe estimate`` writes for that row of the whole log: the
per-sample posterior, ``force_z``, the flag beyond the training states and the posterior
fused over time per wheel or per vehicle, the filters carried from call to call::

    torch.set_num_threads(1)               # the loop's process: tiny networks, one thread
    est = OnlineEstimator.from_run("runs/demo/run")
    for instant in logger:                 # rows of one instant: t, wheel, kappa, ...
        out = est.update(instant)          # a DataFrame, a row per row given
        mu, sd = out["mu_fused_mean"], out["mu_fused_sd"]

What differs from the whole log, by necessity of answering at once: the filter's weight on a
sample depends on the sequence's step between samples, which a log's first chunk gives and
a stream's first samples do not yet, so until a sequence has shown
:data:`~rfe_pyro.data.validation.TIME_STEPS_MIN` steps its rows are answered with the step
seen so far (the first row with the weight at 100 Hz) and its filter is then run again from
its first row with that step: every later answer, and the filter's state, is the whole log's
(at 100 Hz every answer is). The step is the median of those first steps where a log's is the
median of its first chunk's; both are rounded to 3 digits, so a clock's jitter below 0.5 %
changes neither. A static load is not counted (it takes 100 rows of a wheel to judge), nor
the axes' signs (judged on 50 rows with slip); check a recorded log with ``rfe estimate``.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd
from torch import nn

from rfe_pyro.data.io import map_columns
from rfe_pyro.data.logs import validated_chunk
from rfe_pyro.data.row_keys import TrainingRows
from rfe_pyro.data.state_range import StateRange
from rfe_pyro.data.validation import (
    TIME_STEPS_MIN,
    DataError,
    require_columns,
)
from rfe_pyro.inference.estimate import (
    FUSE_BY,
    PASS_THROUGH,
    EstimateConfig,
    EstimateSummary,
    SequenceFilters,
    chunk_estimates,
    source_codes,
    unmapped_columns,
)
from rfe_pyro.inference.fusion import source_steps
from rfe_pyro.inference.log_warnings import LogWarning, log_warnings

__all__ = ["OnlineEstimator"]

#: calls whose median load the summary keeps (what a load in the wrong unit is told by):
#: the first ones, so that a drive of hours does not grow it
_LOAD_MEDIANS = 1024


class _StreamFilters(SequenceFilters):
    """:class:`SequenceFilters` for chunks of any size, down to one row: a sequence's rows
    are kept (log terms and times) until they show :data:`TIME_STEPS_MIN` steps, and each
    call until then filters them from the first, so that the step, once fixed, is the one
    a log's first chunk would give, and the time-step check has its steps to judge."""

    def __init__(self, model: nn.Module, config: EstimateConfig) -> None:
        super().__init__(model, config)
        self.pending: dict[tuple, tuple[np.ndarray, np.ndarray, np.ndarray | None]] = {}

    def sequence(self, key: tuple, rows: str, log_lik: np.ndarray, t: np.ndarray,
                 clock: bool, wheels: np.ndarray | None = None) -> dict[str, np.ndarray]:
        if key in self.states and key not in self.pending:  # its step fixed: a log's chunk
            return super().sequence(key, rows, log_lik, t, clock, wheels)
        n = len(t)
        if key in self.pending:
            # filtered again from its first row, as one chunk (the time-step check is silent
            # until it has TIME_STEPS_MIN steps; a refused call restores both)
            kept_lik, kept_t, kept_wheels = self.pending.pop(key)
            log_lik, t = np.concatenate([kept_lik, log_lik]), np.concatenate([kept_t, t])
            wheels = (None if wheels is None or kept_wheels is None  # a call without them
                      else np.concatenate([kept_wheels, wheels]))
            del self.states[key]
        res = super().sequence(key, rows, log_lik, t, clock, wheels)
        # the steps that fix the filter's: each wheel's own where one filter takes several
        if source_steps(t, source_codes(wheels)).size < TIME_STEPS_MIN:
            self.pending[key] = (log_lik, t, wheels)
        return {k: v[len(t) - n:] for k, v in res.items()}


class OnlineEstimator:
    """A run's friction estimator for samples as they come (see the module's text).

    ``model``, ``guide``: the run's (in eval mode); ``observe`` the forces it reads;
    ``config`` how rows are read and fused, as for ``rfe estimate`` (``chunk_rows`` and
    ``wheel_columns`` do not apply: each call's rows are one chunk in the schema, a row per
    wheel; with ``invalid_rows="skip"`` a row no estimate can use, a sensor's dropout, is
    answered with NaN estimates and ``valid`` False, and the filters go on; so is a row
    without the ``wheel`` or ``run_id`` that names its filter, else refused); ``states``
    the run's training states (rows beyond them flagged); ``baseline`` the run's field
    baseline, quoted by :meth:`warnings`; ``trained`` the run's training rows
    (:func:`~rfe_pyro.inference.workflow.run_training_rows`), counted and warned of as
    ``rfe estimate`` does (a score on them is no held-out figure). :meth:`from_run` fills
    them from a run folder."""

    def __init__(self, model: nn.Module, guide: nn.Module, observe: tuple[str, ...],
                 config: EstimateConfig = EstimateConfig(), states: StateRange | None = None,
                 baseline: dict | None = None, name: str = "the run",
                 trained: TrainingRows | None = None) -> None:
        if config.wheel_columns is not None:
            raise ValueError("OnlineEstimator takes rows in the schema, a row per wheel; give "
                             "each instant's wheels as rows (wheel_columns does not apply)")
        model.eval()
        guide.eval()
        self.model, self.guide, self.observe = model, guide, tuple(observe)
        self.config, self.states, self.baseline, self.name = config, states, baseline, name
        self.trained = trained
        self._require = ("kappa", "alpha", "Fz", *self.observe)
        # what an estimate reads or writes (a logger's other channels cost time), and the
        # columns that name a filter's sequence
        self._columns = tuple(dict.fromkeys((*self._require, *PASS_THROUGH)))
        self._named = FUSE_BY[config.fuse] or ()
        self._filters = (_StreamFilters(model, config) if FUSE_BY[config.fuse] is not None
                         else None)
        self.summary = EstimateSummary(
            states=states, invalid={} if config.invalid_rows == "skip" else None)
        self._calls = 0
        self._rows = 0
        self._of_run = False

    @classmethod
    def from_run(cls, run: str | Path, config: EstimateConfig = EstimateConfig(),
                 ) -> OnlineEstimator:
        """The estimator of the run folder ``run`` (``rfe train``'s), with its training
        states, field baseline and training rows (where its training file is found
        unchanged, as ``rfe estimate`` reads them)."""
        from rfe_pyro.inference.workflow import (
            load_run,
            run_field_baseline,
            run_state_range,
            run_training_rows,
        )

        loaded = load_run(run)
        est = cls(loaded.model, loaded.guide, tuple(loaded.config["model"]["observe"]),
                  config, run_state_range(loaded), run_field_baseline(loaded), str(run),
                  run_training_rows(loaded))
        est._of_run = True  # what it lacks, the run lacks (its warnings say so)
        return est

    def update(self, rows: pd.DataFrame | Mapping[str, object] | Sequence[Mapping[str, object]]
               | np.ndarray) -> pd.DataFrame:
        """Estimate ``rows`` (a frame, or a mapping of column to a value or values: one
        instant's wheels, or more rows in time order; a single value, such as the instant's
        ``t``, holds for every row; or a list of row mappings, or a numpy structured array),
        carrying every sequence's filter on:
        a frame of the columns ``rfe estimate`` writes, a row per row given. Rows are checked
        as a log's are (a refusal raises :class:`~rfe_pyro.data.validation.DataError` naming
        the call's row and column, and leaves the filters as they were)."""
        started = time.perf_counter()
        self._calls += 1
        df = rows if isinstance(rows, pd.DataFrame) else _frame(rows, self._calls)
        source = (f"update {self._calls} (rows {self._rows + 1}-{self._rows + len(df)} so far)"
                  if len(df) else f"update {self._calls} (no rows; {self._rows} so far)")
        df = map_columns(df.reset_index(drop=True), self.config.columns, source)
        # before the columns are cut: the refusal names the given column that looks like one
        # (no rows: the table's own refusal, "empty", says more)
        if len(df):
            require_columns(df, self._require, source, mapping_flag="--columns",
                            optional=PASS_THROUGH)
        if self._rows == 0:  # the stream's columns, as its first rows give them
            self.summary.unmapped = unmapped_columns(df.columns, self.config.fuse)
        df = df[[c for c in self._columns if c in df.columns]]
        chunk = validated_chunk(df, source, self._require, self.config.alpha_unit,
                                skip_invalid=self.config.invalid_rows == "skip",
                                time_unit=self.config.time_unit,
                                named=self._named, mu_gaps=True)
        # a refused call (a sequence's time going back) leaves every filter as it was; the
        # summary counts a call only once its rows are estimated
        saved = None if self._filters is None else (dict(self._filters.states),
                                                    dict(self._filters.pending))
        try:
            out = chunk_estimates(self.model, self.guide, chunk, self.observe, self._filters,
                                  self.states, self.summary, self.config, self.trained)
        except DataError as exc:  # a sequence's time: the call named before the sequence
            if saved is not None:
                self._filters.states, self._filters.pending = saved
            raise DataError(f"{source}: {exc}") from None
        del self.summary.load_medians[_LOAD_MEDIANS:]  # bounded over a long drive
        self._rows += len(df)
        self.summary.seconds += time.perf_counter() - started  # the calls' time, not the wait
        return out

    def warnings(self) -> list[LogWarning]:
        """What ``rfe estimate`` would warn of on the rows seen so far (a static load is not
        counted online)."""
        out = log_warnings(self.summary.to_dict(), self.states, self.name, self.baseline)
        if self.states is None and not self._of_run:  # built from parts: none was given
            out = [LogWarning(w.kind, w.level, "the estimator was given no training states "
                              "(OnlineEstimator(..., states=run_state_range(run)), or "
                              "OnlineEstimator.from_run): rows beyond them are not flagged")
                   if w.kind == "no_states" else w for w in out]
        return out


def _frame(rows: object, call: int) -> pd.DataFrame:
    """A mapping of column to a value or values as a frame: a single value (an instant's
    ``t``, the vehicle's ``run_id``) holds for every row of the others; refused by name where
    the arrays' lengths differ. A sequence of mappings (a row each, as a logger's records
    come) and a numpy structured array are frames of their rows; anything else is refused
    naming what is taken."""
    if isinstance(rows, np.ndarray) and rows.dtype.names:
        return pd.DataFrame.from_records(rows)
    if isinstance(rows, (list, tuple)) and all(isinstance(r, Mapping) for r in rows):
        return pd.DataFrame.from_records(list(rows))
    if not isinstance(rows, (Mapping, pd.Series)):  # a Series: one row, its index the columns
        raise DataError(f"update {call}: rows of type {type(rows).__name__} are not taken; give "
                        "a DataFrame, a mapping of column to values, a list of row mappings "
                        "or a numpy structured array")
    arrays = {k: np.asarray(v) for k, v in rows.items()}
    lengths = {k: len(v) for k, v in arrays.items() if v.ndim > 0}
    if len(set(lengths.values())) > 1:
        raise DataError(f"update {call}: the columns hold different numbers of values ("
                        + ", ".join(f"{k} {n}" for k, n in lengths.items())
                        + "); give one value per column for one row, a single value for "
                          "every row (t, run_id), or equal-length arrays")
    n = next(iter(lengths.values()), 1)
    return pd.DataFrame({k: np.repeat(v, n) if v.ndim == 0 else v for k, v in arrays.items()})
