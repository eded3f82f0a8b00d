"""Friction on a measurement log: per-sample posteriors and their fusion over time, streamed
in chunks so that a log of any length runs in bounded memory.

Per row: the amortized posterior's mean, sd and 5/50/95 % quantiles (from the distribution
itself, any guide family), the excitation level, whether the row lies beyond the run's
training states (:mod:`rfe_pyro.data.state_range`) and, with fusion, the filtered posterior
(:mod:`rfe_pyro.inference.fusion`) per wheel or per vehicle.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Mapping, MutableMapping, Sequence
from contextlib import ExitStack
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from torch import Tensor, nn

from rfe_pyro.data.csvfiles import (
    CsvFormat,
    create_text,
    output_compression,
    table_output_format,
)
from rfe_pyro.data.logs import LogChunk, iter_log_chunks
from rfe_pyro.data.row_keys import TrainingRows
from rfe_pyro.data.schema import OPTIONAL_KEYS, TIME_UNITS, excitation
from rfe_pyro.data.state_range import StateRange
from rfe_pyro.data.tensors import frame_tensors
from rfe_pyro.data.validation import (
    DataError,
    ValueFault,
    atomic_path,
    check_time_order,
    check_time_repeats,
    check_time_step,
    unmapped_look_alikes,
)
from rfe_pyro.data.wide import WheelColumns
from rfe_pyro.fields import check_kinds
from rfe_pyro.inference.fusion import FilterState, FusionConfig, fuse
from rfe_pyro.inference.predict import SUMMARY_COLUMNS, posterior_summary
from rfe_pyro.processes import from_bytes, spawn_pool, spawnable, to_bytes

__all__ = ["EstimateConfig", "EstimateSummary", "estimate_log", "estimate_logs",
           "unmapped_columns", "check_log_head", "estimate_rows", "FUSE_BY", "source_codes",
           "PASS_THROUGH", "INVALID_ROWS", "log_prior_on", "constant_load", "CONSTANT_LOAD_SD",
           "CONSTANT_LOAD_ROWS", "force_z", "MISFIT_Z", "sequences", "zero_forces",
           "sequence_rows", "SequenceFilters", "chunk_estimates"]

#: how rows are grouped into filtered sequences: the columns that name one sequence
FUSE_BY = {"wheel": ("run_id", "wheel"), "vehicle": ("run_id",), "none": None}
#: input columns copied to the output beside the estimates, when present
PASS_THROUGH = OPTIONAL_KEYS
#: what becomes of rows whose values no estimate can use (NaN, a lifted wheel's load of 0):
#: the log is refused, naming the first; or they are written unestimated (``valid`` False)
INVALID_ROWS = ("refuse", "skip")
#: a wheel's load whose relative sd over at least CONSTANT_LOAD_ROWS rows of a chunk is below
#: this does not change: a static load, which no measured one is (the simulated test runs'
#: wheels 4.8-28 %; the paper's sensor noise alone, 100 N, is 2.5 % of 4 kN). Friction is
#: read from the forces against the load, so a load that does not follow the weight
#: transfer biases it: the demo run's 20,072 test rows with each wheel's median load, MAE
#: 0.130 against 0.079, 90 % coverage 67.4 against 91.8 %, fused MAE 0.135 against 0.062
CONSTANT_LOAD_SD = 1e-3
CONSTANT_LOAD_ROWS = 100
#: a row whose largest force residual, as a standard normal quantile of the model's own
#: likelihood (``force_z``, the least of it at the estimate's 5, 50 and 95 % quantiles),
#: exceeds this has forces that no friction the estimate finds plausible explains (the share
#: of a log's rows from which ``rfe estimate`` warns: log_warnings.MISFIT_WARN_SHARE)
MISFIT_Z = 3.0
#: the columns of the read-out whose friction values force_z tries per row (its 5, 50, 95 %)
_PLAUSIBLE = [SUMMARY_COLUMNS.index(c) for c in ("mu_q05", "mu_q50", "mu_q95")]
#: the fused posterior's read-outs, written as ``mu_fused_<name>``
_FUSED = ("mean", "sd", "q05", "q50", "q95")
#: rows per piece of the read-out: the fusion grid's log densities make (481, rows, K)
#: temporaries for a K-component mixture, which at 1,024 rows stay near the cache's size
#: (12 MB for K = 6): on the demo's run, 20,072 rows' grid terms 1.2-1.4 s against 2.9-3.2 s
#: at 8,192 rows, `rfe estimate` 1.7-2.2 s against 3.7, the same bytes here (each element's
#: ops are its own; see data.tensors.rows_per_chunk for the last bit). Not CHUNK_BYTES'
#: size (34 rows): each piece also runs the guide's networks, which smaller pieces slow
#: (256 rows 1.34-1.38 s, 512 rows 1.13-1.15 s, 1,024 1.22-1.36 s)
_PIECE = 1024
#: rows :func:`check_log_head` reads of each log of a batch before any is estimated
_HEAD_ROWS = 1024
#: the way past a refused row, added to its error
_SKIP_HINT = ("to estimate the other rows and write such rows unestimated, use "
              "invalid_rows='skip' (CLI: --invalid-rows skip)")


@dataclass(frozen=True)
class EstimateConfig:
    """``chunk_rows``: rows read, estimated and written at a time (memory is bounded by it);
    ``fuse``: "wheel" (one filter per run and wheel), "vehicle" (all wheels of a run in one
    filter: they share the road) or "none"; ``fusion``: the filter's settings;
    ``alpha_unit`` the log's slip-angle unit; ``columns`` the log's own names of schema
    columns (schema name -> log column, as ``rfe train --columns``); ``invalid_rows`` one of
    :data:`INVALID_ROWS`: with "skip" every row is written, those whose values no estimate
    can use with NaN estimates and ``valid`` False, and the filter fuses the others (a gap
    in time, as a dropout is); ``time_unit`` the unit of the log's ``t`` (one of
    :data:`~rfe_pyro.data.schema.TIME_UNITS`; the output's ``t`` is in seconds);
    ``wheel_columns`` the layout of a log with a column per wheel
    (:class:`~rfe_pyro.data.wide.WheelColumns`), read and written a row per wheel."""

    chunk_rows: int = 65536
    fuse: str = "wheel"
    fusion: FusionConfig = field(default_factory=FusionConfig)
    alpha_unit: str = "rad"
    columns: Mapping[str, str] = field(default_factory=dict)
    invalid_rows: str = "refuse"
    time_unit: str = "s"
    wheel_columns: WheelColumns | None = None

    def __post_init__(self) -> None:
        check_kinds(self)  # a value of another kind is named before it is compared
        if self.chunk_rows < 1:
            raise ValueError("chunk_rows must be >= 1")
        if not all(isinstance(k, str) and k and isinstance(v, str) and v
                   for k, v in self.columns.items()):
            raise ValueError("columns must map schema names to the log's column names "
                             "(non-empty strings)")
        if self.fuse not in FUSE_BY:
            raise ValueError(f"fuse must be one of {', '.join(FUSE_BY)}, got {self.fuse!r}")
        if self.invalid_rows not in INVALID_ROWS:
            raise ValueError(f"invalid_rows must be one of {', '.join(INVALID_ROWS)}, got "
                             f"{self.invalid_rows!r}")
        if self.time_unit not in TIME_UNITS:
            raise ValueError(f"time_unit must be one of {', '.join(TIME_UNITS)}, got "
                             f"{self.time_unit!r}")


@dataclass
class EstimateSummary:
    """Rows, seconds, the rows whose per-sample median friction is below zero, which no
    road has (the estimator's error, or forces that no friction it learned explains: on the
    demo run's 20,072 simulated test rows none, the same rows with a fifth of their forces
    5.7 %; the tests' short paper-recipe fit 1.0 % of a simulated log) and, when the log carries
    the true ``mu``, per-sample and fused MAE and 90 % interval coverage (the fused ones
    compound any miscalibration of the per-sample q). Given the run's training states, the
    rows beyond them, in all and per way (:data:`~rfe_pyro.data.state_range.BEYOND`), and the
    log's median load (the median of its chunks' medians, exact for one chunk). ``csv``: a
    CSV log's encoding, separator and decimal mark as read; ``constant_load``: the rows of
    wheels whose load does not change (:func:`constant_load`: a static load, which biases
    friction); ``misfit``: the rows whose forces the model does not explain at their estimate
    (:func:`force_z` above :data:`MISFIT_Z`; None for a likelihood without a cdf);
    ``training``: the rows that are rows of the run's training file (and
    ``training_scored`` of them scored against ``mu``: no held-out figure)."""

    rows: int = 0
    seconds: float = 0.0
    below_zero: int = 0
    scored: int = 0
    abs_err: float = 0.0
    inside: float = 0.0
    fused_abs_err: float = 0.0
    fused_inside: float = 0.0
    states: StateRange | None = None
    beyond: dict[str, int] = field(default_factory=dict)
    beyond_any: int = 0
    load_medians: list[float] = field(default_factory=list)
    invalid: dict[str, int] | None = None  # per fault, with invalid_rows="skip"
    invalid_rows: int = 0
    csv: CsvFormat | None = None
    constant_load: int = 0  # rows of wheels whose load does not change (constant_load)
    misfit: int | None = 0  # rows whose force_z exceeds MISFIT_Z; None: the family has no cdf
    #: every sequence filtered so far, its key and the columns that name it (alike_names)
    sequences: dict[tuple, tuple[str, ...]] = field(default_factory=dict)
    #: rows that are rows of the run's training file, in all and among the scored ones;
    #: None: not looked for (the run's training file not at hand)
    training: int | None = None
    training_scored: int = 0
    #: optional columns the log lacks but has a look-alike of, not used (unmapped_columns)
    unmapped: dict[str, str] = field(default_factory=dict)
    #: per observed force, the rows where it is exactly 0 (zero_forces)
    zero_force: dict[str, int] = field(default_factory=dict)

    def add_zero_forces(self, counts: Mapping[str, int]) -> None:
        for c, n in counts.items():
            if n:
                self.zero_force[c] = self.zero_force.get(c, 0) + n

    def add_invalid(self, faults: dict[str, int], rows: int) -> None:
        """Rows written unestimated, per fault (a row may have more than one)."""
        self.rows += rows
        self.invalid_rows += rows
        for fault, n in faults.items():
            self.invalid[fault] = self.invalid.get(fault, 0) + n

    def add(self, out: Mapping[str, np.ndarray] | pd.DataFrame,
            beyond: dict[str, np.ndarray] | None = None,
            load_median: float | None = None, trained: np.ndarray | None = None) -> None:
        """Count a chunk's estimates (``out``, a frame or a mapping of column to values);
        ``trained``: which of its rows are training rows (None: not looked for)."""
        col = {c: np.asarray(out[c]) for c in ("force_z", "mu_q50", "mu_mean", "mu_q05",
                                               "mu_q95", "mu", "mu_fused_mean",
                                               "mu_fused_q05", "mu_fused_q95",
                                               "beyond_training") if c in out}
        z = col["force_z"]
        self.rows += len(z)
        if np.isnan(z).all():
            self.misfit = None
        elif self.misfit is not None:
            self.misfit += int((z > MISFIT_Z).sum())
        self.below_zero += int((col["mu_q50"] < 0).sum())
        if beyond is not None:
            for way, rows in beyond.items():
                self.beyond[way] = self.beyond.get(way, 0) + int(rows.sum())
            self.beyond_any += int(col["beyond_training"].sum())
        if load_median is not None:
            self.load_medians.append(load_median)
        if trained is not None:
            self.training = (self.training or 0) + int(trained.sum())
        if "mu" not in col:
            return
        known = np.isfinite(col["mu"])  # a log's rows without a reference are not scored
        if trained is not None:
            self.training_scored += int((trained & known).sum())
        col = {c: v[known] for c, v in col.items()} if not known.all() else col
        y = col["mu"]
        self.scored += len(y)
        self.abs_err += float(np.abs(col["mu_mean"] - y).sum())
        self.inside += float(((col["mu_q05"] <= y) & (y <= col["mu_q95"])).sum())
        if "mu_fused_mean" in col:
            self.fused_abs_err += float(np.abs(col["mu_fused_mean"] - y).sum())
            self.fused_inside += float(((col["mu_fused_q05"] <= y)
                                        & (y <= col["mu_fused_q95"])).sum())

    def to_dict(self) -> dict:
        d = {"rows": self.rows, "seconds": self.seconds,
             "rows_per_second": self.rows / max(self.seconds, 1e-9),
             "rows_below_zero": self.below_zero, "rows_constant_load": self.constant_load,
             "rows_misfit": self.misfit}
        if self.csv is not None:
            d["csv"] = self.csv.to_dict()
        if self.invalid is not None:
            d.update(rows_invalid=self.invalid_rows, invalid=dict(self.invalid))
        if self.load_medians:
            d["load_median"] = float(np.median(self.load_medians))
        if alike := alike_names(self.sequences):
            d["alike_names"] = alike
        if self.unmapped:
            d["unmapped_columns"] = dict(self.unmapped)
        if self.zero_force:
            d["zero_force"] = dict(self.zero_force)
        if self.states is not None:
            d.update(rows_beyond_training=self.beyond_any, beyond_training=dict(self.beyond),
                     training_states=self.states.to_dict())
        if self.training is not None:
            d["rows_training"] = self.training
        if self.scored:
            n = self.scored
            d.update(rows_scored=n, mae=self.abs_err / n, coverage_90=self.inside / n)
            if self.training is not None:
                d["rows_scored_training"] = self.training_scored
            if self.fused_abs_err or self.fused_inside:
                d.update(fused_mae=self.fused_abs_err / n, fused_coverage_90=self.fused_inside / n)
        return d


def unmapped_columns(columns: Iterable[object], fuse: str) -> dict[str, str]:
    """The optional columns an estimate fused by ``fuse`` would use (the filter's keys and
    time, the reference ``mu``) that ``columns`` lacks but has a look-alike of, each with
    that column (:func:`~rfe_pyro.data.validation.unmapped_look_alikes`)."""
    keys = FUSE_BY[fuse]
    used = ("mu",) if keys is None else (*keys, "t", "mu")
    return unmapped_look_alikes(columns, used)


def sequences(df: pd.DataFrame, by: tuple[str, ...]) -> tuple[list[str], dict[tuple, np.ndarray]]:
    """The sequences of ``df``'s rows named by the columns of ``by`` that it has (all its rows
    one sequence where it has none): those columns, and per key (a tuple) its rows' indices
    in order, the keys in order of first appearance: pandas' groupby's, at half its cost on
    a real-time call's few rows. A row missing a key's value is in no sequence (as in
    groupby), which is why a log's reader refuses or skips it before the filter
    (:func:`~rfe_pyro.data.validation.check_named`)."""
    keys = [c for c in by if c in df.columns]
    if not keys:
        return keys, {(): np.arange(len(df))}
    factors = [pd.factorize(df[c]) for c in keys]  # codes in order of appearance, -1 missing
    code = factors[0][0].astype(np.int64)
    for codes, uniques in factors[1:]:
        code = np.where((code < 0) | (codes < 0), -1, code * len(uniques) + codes)
    named = np.flatnonzero(code >= 0)
    if not named.size:
        return keys, {}
    group = pd.factorize(code[named])[0]  # the sequences numbered by first appearance
    n = int(group.max()) + 1
    # a stable sort of small ids is a radix sort, linear in the rows as groupby's
    order = np.argsort(group.astype(np.int16) if n < 2**15 else group, kind="stable")
    rows = np.split(named[order], np.cumsum(np.bincount(group, minlength=n))[:-1])
    return keys, {tuple(uniques[codes[idx[0]]] for codes, uniques in factors): idx
                  for idx in rows}


def _plain(name: object) -> object:
    """A sequence's name as written in a summary: numpy's scalars as Python's."""
    return name.item() if isinstance(name, np.generic) else name


def alike_names(sequences: Mapping[tuple, tuple[str, ...]]) -> list[dict[str, list]]:
    """The sequences (``{key: the columns that name it}``, as :func:`sequences` gives them)
    whose names differ only in case or in spaces around them, each group as
    ``{column: [its names]}`` (one name where the group's agree, e.g. its run_id): a wheel
    written "FL" on some rows and "FL " or "fl" on others (a logger's export, a hand edit) is
    filtered as two wheels, each on part of the samples (the demo's run on a test run with
    every seventh row's wheel in lower case: fused MAE 0.068 against 0.065)."""
    groups: dict[tuple, list[tuple]] = {}
    for key, cols in sequences.items():
        norm = tuple(v.strip().casefold() if isinstance(v, str) else v for v in key)
        groups.setdefault((cols, norm), []).append(key)
    out = []
    for (cols, _), keys in groups.items():
        if len(keys) > 1:
            out.append({c: sorted({_plain(k[j]) for k in keys}, key=str)
                        for j, c in enumerate(cols)})
    return out


def sequence_rows(keys: list[str], key: tuple) -> str:
    """A sequence named in an error: ``"the log's rows of run_id 3, wheel FL"``."""
    where = ", ".join(f"{c} {v}" for c, v in zip(keys, key, strict=True))
    return f"the log's rows{' of ' + where if where else ''}"


def zero_forces(df: pd.DataFrame, observe: tuple[str, ...]) -> dict[str, int]:
    """Per observed force, the rows of ``df`` where it is exactly 0: no measured force is
    (a simulated or logged force has noise in its last digits), but a channel a logger fills
    with 0 where it is not logged, or a vehicle standing still, is; the model reads such a
    0 as a measurement."""
    return {c: int((df[c].to_numpy() == 0.0).sum()) for c in observe}


def constant_load(df: pd.DataFrame) -> np.ndarray:
    """Which rows belong to a wheel (run and wheel, where the table names them) whose load
    ``Fz`` does not change in ``df``: relative sd below :data:`CONSTANT_LOAD_SD` over at least
    :data:`CONSTANT_LOAD_ROWS` rows."""
    fz = df["Fz"].to_numpy()
    out = np.zeros(len(df), dtype=bool)
    for idx in sequences(df, FUSE_BY["wheel"])[1].values():
        if len(idx) >= CONSTANT_LOAD_ROWS and fz[idx].std() < CONSTANT_LOAD_SD * fz[idx].mean():
            out[idx] = True
    return out


@torch.no_grad()
def force_z(model: nn.Module, mu: Tensor, inputs: Tensor, obs: Tensor) -> np.ndarray:
    """Per row (and per value of ``mu``, (N,) or (S, N)), the largest |z| of its forces, z the
    standard normal quantile of each force's cdf under the model's own likelihood
    p(F | mu, state) at ``mu`` (a misfit read-out that uses the distribution itself, any
    family with a cdf): about N(0, 1) where the model explains the forces (less spread, mu
    being fitted to them). NaN for a likelihood family without a cdf (torch's Student-t)."""
    lik = model.likelihood_dist(mu, inputs)
    base = lik.base_dist if isinstance(lik, torch.distributions.Independent) else lik
    try:
        u = base.cdf(obs).double()
    except NotImplementedError:
        return np.full(tuple(mu.shape), np.nan)
    z = torch.special.ndtri(u.clamp(1e-15, 1 - 1e-15))
    return z.abs().amax(-1).numpy()


def estimate_rows(model: nn.Module, guide: nn.Module, df: pd.DataFrame,
                  observe: tuple[str, ...], grid: np.ndarray | None = None,
                  ) -> tuple[pd.DataFrame, np.ndarray | None]:
    """Per-sample estimates of ``df``'s rows (with :func:`force_z`, the least at the
    estimate's 5, 50 and 95 % quantiles) and,
    with ``grid``, each row's log likelihood term log q(mu | F) - log p(mu) on it (N, G), for
    fusion. The rows are taken as :func:`~rfe_pyro.data.io.validate_table` returns them and
    not checked here (a NaN ends in the guide's argument check): a frame from a user goes
    through ``OnlineEstimator.update`` or ``validate_table`` first."""
    cols, log_lik = _row_columns(model, guide, df, observe, grid)
    return pd.DataFrame(cols), log_lik


@torch.no_grad()
def _row_columns(model: nn.Module, guide: nn.Module, df: pd.DataFrame,
                 observe: tuple[str, ...], grid: np.ndarray | None,
                 ) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
    """:func:`estimate_rows`' columns as arrays (a frame is built once, when every column
    is in: a real-time call of one instant spent a third of its time inserting columns)."""
    inputs, obs = frame_tensors(df, observe)
    out = {c: df[c].to_numpy() for c in PASS_THROUGH if c in df.columns}
    summary = np.empty((len(df), len(SUMMARY_COLUMNS)))
    misfit = np.empty(len(df))
    # (N, G) in float32, filled in pieces: the temporaries of log_prob stay small
    log_lik = None if grid is None else np.empty((len(df), len(grid)), dtype=np.float32)
    for i in range(0, len(df), _PIECE):
        sl = slice(i, i + _PIECE)
        x, f = inputs[sl], obs[sl]
        q = guide.posterior(x, f)
        s = posterior_summary(q)
        summary[sl] = s.double().numpy()
        # the best of the estimate's 5, 50 and 95 % quantiles: the forces that no friction
        # the estimate finds plausible explains, not the guide's own error at its median
        misfit[sl] = force_z(model, s[:, _PLAUSIBLE].T, x, f).min(0)
        if log_lik is not None:
            g = torch.as_tensor(grid, dtype=x.dtype)[:, None].expand(-1, len(x))
            log_lik[sl] = (q.log_prob(g) - model.prior_dist(x).log_prob(g)).T.numpy()
    for j, col in enumerate(SUMMARY_COLUMNS):
        out[col] = summary[:, j]
    out["excitation"] = excitation(df["kappa"].to_numpy(), df["alpha"].to_numpy())
    out["force_z"] = misfit
    if log_lik is None:
        return out, None
    return out, np.where(np.isfinite(log_lik), log_lik, np.float32(-1e30))


def log_prior_on(model: nn.Module, grid: np.ndarray) -> np.ndarray:
    """The population prior's log density on ``grid`` (what each fused term divides out)."""
    g = torch.as_tensor(grid, dtype=torch.float32)
    with torch.no_grad():
        # the population prior (a learned p(mu | state) names its own: state 0 is no state)
        population = getattr(model.prior, "population", None)
        prior = (population.distribution(torch.zeros(len(g), 3)) if population is not None
                 else model.prior_dist(torch.zeros(len(g), 3)))
        lp = prior.log_prob(g).double().numpy()
    return np.where(np.isfinite(lp), lp, -1e30)


class SequenceFilters:
    """The filters of every sequence seen so far, carried from chunk to chunk."""

    def __init__(self, model: nn.Module, config: EstimateConfig) -> None:
        self.config = config.fusion
        self.by = FUSE_BY[config.fuse]
        self.grid = self.config.points()
        self.log_prior = log_prior_on(model, self.grid)
        self.states: dict[tuple, FilterState] = {}
        self.named: dict[tuple, tuple[str, ...]] = {}  # every sequence's columns (alike_names)

    def __call__(self, df: pd.DataFrame, out: MutableMapping[str, np.ndarray],
                 log_lik: np.ndarray) -> None:
        """Filter ``df``'s rows (their terms ``log_lik``) on, per sequence, writing the
        fused columns into ``out`` (a frame, or a mapping of column to values)."""
        keys, groups = sequences(df, self.by)
        self.named.update(dict.fromkeys(groups, tuple(keys)))
        cols = {k: np.empty(len(df)) for k in _FUSED}
        clock = df["t"].to_numpy() if "t" in df.columns else None
        wheels = df["wheel"].to_numpy() if self.by == FUSE_BY["vehicle"] and \
            "wheel" in df.columns else None
        for key, idx in groups.items():
            prev = self.states.get(key)
            if clock is not None:
                t = clock[idx]
            else:  # no clock: the sample rate, counted on from the samples seen
                seen = prev.count if prev is not None else 0
                t = (seen + np.arange(len(idx))) / self.config.rate_hz
            res = self.sequence(key, sequence_rows(keys, key), log_lik[idx], t,
                                clock is not None, None if wheels is None else wheels[idx])
            for k in cols:
                cols[k][idx] = res[k]
        for k in _FUSED:
            out[f"mu_fused_{k}"] = cols[k]

    def sequence(self, key: tuple, rows: str, log_lik: np.ndarray, t: np.ndarray,
                 clock: bool, wheels: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """One sequence's rows of a chunk filtered on from its state (``rows`` names them in
        errors; ``clock``: ``t`` is the log's, whose step is checked; ``wheels``: the rows'
        wheels where one filter takes several, each sampled at its own step)."""
        prev = self.states.get(key)
        check_time_order(t, rows, prev.t if prev is not None else None)
        sources = source_codes(wheels)
        if clock:
            if self.by != FUSE_BY["vehicle"] or sources is not None:  # one source a row
                check_time_repeats(t, rows, sources, log_lik)
            check_time_step(t, rows)
        res, self.states[key] = fuse(log_lik, t, self.log_prior, self.config, prev, sources)
        return res


def source_codes(wheels: np.ndarray | None) -> np.ndarray | None:
    """The rows' wheels as the integer codes :func:`~rfe_pyro.inference.fusion.fuse` takes
    (None: one source)."""
    return None if wheels is None else pd.factorize(wheels)[0]


def _estimate_usable(model: nn.Module, guide: nn.Module, df: pd.DataFrame,
                     observe: tuple[str, ...], fuser: SequenceFilters | None,
                     states: StateRange | None, summary: EstimateSummary,
                     trained: TrainingRows | None = None) -> pd.DataFrame:
    """The estimates of one validated chunk of a log (``df``, rows with usable values): per
    sample, filtered on by ``fuser`` (None: no fusion), flagged beyond ``states``, and counted
    into ``summary`` (with its rows among ``trained``, when given)."""
    out, log_lik = _row_columns(model, guide, df, observe, fuser.grid if fuser else None)
    if fuser is not None:
        fuser(df, out, log_lik)
        summary.sequences.update(fuser.named)
    beyond = None
    if states is not None:
        beyond = states.beyond(df["kappa"].to_numpy(), df["alpha"].to_numpy(),
                               df["Fz"].to_numpy())
        out["beyond_training"] = np.logical_or.reduce(list(beyond.values()))
    summary.add(out, beyond, float(np.median(df["Fz"].to_numpy())),
                None if trained is None else trained.of(df))
    return pd.DataFrame(out)


def chunk_estimates(model: nn.Module, guide: nn.Module, chunk: LogChunk,
                    observe: tuple[str, ...], fuser: SequenceFilters | None,
                    states: StateRange | None, summary: EstimateSummary,
                    config: EstimateConfig,
                    trained: TrainingRows | None = None) -> pd.DataFrame | None:
    """The estimates of a chunk as read (:func:`~rfe_pyro.data.logs.validated_chunk`): its
    usable rows', filtered on by ``fuser`` (None: no fusion), flagged beyond ``states`` and
    counted into ``summary``; with ``config.invalid_rows="skip"`` every row of it, those no
    estimate can use with NaN estimates and ``valid`` False (counted too); None for a chunk
    of no rows; ``trained``: the run's training rows, counted in ``summary``."""
    out = None
    if len(chunk.rows):
        out = _estimate_usable(model, guide, chunk.rows, observe, fuser, states, summary,
                               trained)
        summary.add_zero_forces(zero_forces(chunk.rows, observe))
    if config.invalid_rows == "skip":
        summary.add_invalid(chunk.faults, int((~chunk.valid).sum()))
        out = _with_invalid(out, chunk, _estimate_columns(fuser is not None,
                                                          states is not None),
                            TIME_UNITS[config.time_unit])
    return out


def estimate_log(model: nn.Module, guide: nn.Module, source: str | Path, out_path: str | Path,
                 observe: tuple[str, ...], config: EstimateConfig = EstimateConfig(),
                 on_chunk: Callable[[pd.DataFrame], None] | None = None,
                 states: StateRange | None = None, *,
                 trained: TrainingRows | None = None) -> EstimateSummary:
    """Estimate every row of the log ``source`` and write ``out_path`` (.parquet or .csv),
    chunk by chunk, into a temporary file beside it that replaces it only when complete.
    ``on_chunk(output_rows)`` is called after each chunk (progress, plots). ``states``: the
    run's training states (:func:`~rfe_pyro.inference.workflow.run_state_range`); with them
    each row says whether it lies beyond them (``beyond_training``), where no check of the
    run has looked. A row whose values no estimate can use is refused, naming its file row,
    or with ``config.invalid_rows="skip"`` written with NaN estimates and ``valid`` False
    (counted per fault in the summary). ``trained``: the run's training rows
    (:func:`~rfe_pyro.inference.workflow.run_training_rows`); with them the summary counts
    the log's rows among them (a score on them is no held-out figure)."""
    return estimate_logs(model, guide, [(source, out_path)], observe, config,
                         None if on_chunk is None else lambda _, out: on_chunk(out),
                         states, trained=trained)[0]


def estimate_logs(model: nn.Module, guide: nn.Module,
                  jobs: Sequence[tuple[str | Path, str | Path]], observe: tuple[str, ...],
                  config: EstimateConfig = EstimateConfig(),
                  on_chunk: Callable[[int, pd.DataFrame], None] | None = None,
                  states: StateRange | None = None, *, workers: int = 1,
                  on_log: Callable[[int, EstimateSummary], None] | None = None,
                  before_commit: Callable[[list[Path]], None] | None = None,
                  trained: TrainingRows | None = None) -> list[EstimateSummary]:
    """:func:`estimate_log` on each (log, output path) of ``jobs``, all or nothing: every
    output is built beside its target and the outputs replace their targets together once
    every log is done, so a log refused half-way leaves none of them written (and every
    earlier file at those paths intact). Each log is checked by :func:`check_log_head`
    before any is estimated, so a mistake in the last is found at once.

    ``workers``: spawned processes estimating logs side by side, one thread each (each
    output the same bytes as one process writes; modules defined in ``__main__`` run in
    this process). ``on_chunk(job, output_rows)`` is called after each chunk, ``job`` the
    index into ``jobs`` (in this process only: refused with ``workers`` > 1);
    ``on_log(job, summary)`` as each log is done, in order; ``before_commit(paths)`` with
    the finished outputs' temporary paths before any replaces its target (what it raises
    leaves none written)."""
    jobs = [(Path(src), Path(out)) for src, out in jobs]
    workers = min(workers, len(jobs))  # one log: this process, whatever was asked
    if on_chunk is not None and workers > 1:
        raise ValueError("on_chunk sees the chunks of this process only; use on_log with "
                         "workers > 1")
    for _, out in jobs:
        table_output_format(out)  # refused before any work
    # an output onto a log would replace it: compared as os.path.samefile does, once a file
    logs = {(st.st_dev, st.st_ino) for st in (src.stat() for src, _ in jobs if src.exists())}
    targets: set[Path] = set()
    for src, out in jobs:
        if out.exists() and (out.stat().st_dev, out.stat().st_ino) in logs:
            raise DataError(f"{out}: is a log to estimate; give the output another name "
                            f"(the log {src}'s output would replace it)")
        if out.absolute() in targets:
            raise DataError(f"{out.absolute()}: two logs would be written there; give each "
                            "its own output")
        targets.add(out.absolute())
    if len(jobs) > 1:
        for src, _ in jobs:
            check_log_head(src, _required(observe), config)
    model.eval()
    guide.eval()
    if workers > 1 and not spawnable(model, guide):
        workers = 1
    with ExitStack() as stack:  # the outputs' temporary files, renamed only if all succeed
        tmps = [stack.enter_context(atomic_path(out)) for _, out in jobs]
        tasks = [(src, tmp, table_output_format(out)) for (src, out), tmp in
                 zip(jobs, tmps, strict=True)]
        if workers > 1:
            summaries = _estimate_spread(model, guide, tasks, observe, config, states,
                                         workers, on_log, trained)
        else:
            summaries = []
            for i, (src, tmp, fmt) in enumerate(tasks):
                summaries.append(_estimate_into(
                    model, guide, src, tmp, fmt, observe, config,
                    None if on_chunk is None else partial(on_chunk, i), states, trained))
                if on_log is not None:
                    on_log(i, summaries[-1])
        if before_commit is not None:
            before_commit(tmps)
        return summaries


def _estimate_spread(model: nn.Module, guide: nn.Module, tasks: list[tuple[Path, Path, str]],
                     observe: tuple[str, ...], config: EstimateConfig,
                     states: StateRange | None, workers: int,
                     on_log: Callable[[int, EstimateSummary], None] | None,
                     trained: TrainingRows | None) -> list[EstimateSummary]:
    """The logs of ``tasks`` (log, temporary output, format) in ``workers`` spawned
    processes, their summaries in order."""
    sent = to_bytes((model, guide))
    summaries = []
    with spawn_pool(workers) as pool:
        futures = [pool.submit(_estimate_worker, sent, src, tmp, fmt, observe, config, states,
                               trained)
                   for src, tmp, fmt in tasks]
        for i, future in enumerate(futures):
            summaries.append(future.result())  # a log's refusal is raised here, as it was
            if on_log is not None:
                on_log(i, summaries[-1])
    return summaries


#: a worker's modules, rebuilt once per process from the bytes they were sent as
_WORKER_MODULES: dict[str, tuple[nn.Module, nn.Module]] = {}


def _estimate_worker(sent: bytes, src: Path, tmp: Path, fmt: str, observe: tuple[str, ...],
                     config: EstimateConfig, states: StateRange | None,
                     trained: TrainingRows | None) -> EstimateSummary:
    """One log of :func:`_estimate_spread`, in a spawned worker on one thread."""
    import hashlib

    torch.set_num_threads(1)
    key = hashlib.sha256(sent).hexdigest()
    if key not in _WORKER_MODULES:
        _WORKER_MODULES.clear()
        model, guide = from_bytes(sent)
        _WORKER_MODULES[key] = (model.eval(), guide.eval())
    model, guide = _WORKER_MODULES[key]
    return _estimate_into(model, guide, src, tmp, fmt, observe, config, None, states, trained)


def check_log_head(source: str | Path, require: tuple[str, ...],
                   config: EstimateConfig = EstimateConfig()) -> None:
    """Read and validate the first rows of the log ``source`` as :func:`estimate_log`
    would (its format, the columns ``require``, units and first values), raising its
    error: a mistake a batch would otherwise find only when it reaches the log."""
    chunks = iter_log_chunks(source, _HEAD_ROWS, require, config.alpha_unit, config.columns,
                             skip_invalid=config.invalid_rows == "skip",
                             time_unit=config.time_unit, wheel_columns=config.wheel_columns,
                             named=FUSE_BY[config.fuse] or (), mu_gaps=True)
    try:
        next(chunks, None)
    except ValueFault as exc:
        raise ValueFault(f"{exc}; {_SKIP_HINT}") from None
    finally:
        chunks.close()  # the reader's file is closed with the generator


def _required(observe: tuple[str, ...]) -> tuple[str, ...]:
    """The columns a log needs for the estimator: the state and the observed forces."""
    return ("kappa", "alpha", "Fz", *observe)


def _estimate_into(model: nn.Module, guide: nn.Module, source: Path, tmp: Path, fmt: str,
                   observe: tuple[str, ...], config: EstimateConfig,
                   on_chunk: Callable[[pd.DataFrame], None] | None,
                   states: StateRange | None,
                   trained: TrainingRows | None = None) -> EstimateSummary:
    """The work of :func:`estimate_log`, written into ``tmp`` in the format ``fmt``."""
    fuser = SequenceFilters(model, config) if FUSE_BY[config.fuse] is not None else None
    skip = config.invalid_rows == "skip"
    summary = EstimateSummary(states=states, invalid={} if skip else None,
                              training=None if trained is None else 0)
    t0 = time.perf_counter()
    writer = None
    try:
        for chunk in iter_log_chunks(source, config.chunk_rows, _required(observe),
                                     config.alpha_unit, config.columns, skip_invalid=skip,
                                     time_unit=config.time_unit,
                                     wheel_columns=config.wheel_columns,
                                     named=FUSE_BY[config.fuse] or (), mu_gaps=True):
            summary.csv = chunk.csv
            if writer is None:  # the first chunk: a file's columns are its first chunk's
                summary.unmapped = unmapped_columns(chunk.raw.columns, config.fuse)
            out = chunk_estimates(model, guide, chunk, observe, fuser, states, summary, config,
                                  trained)
            if len(chunk.rows):
                summary.constant_load += int(constant_load(chunk.rows).sum())
            writer = _write(out, tmp, fmt, writer)
            if on_chunk is not None:
                on_chunk(out)
    except ValueFault as exc:
        raise ValueFault(f"{exc}; {_SKIP_HINT}") from None
    finally:
        if writer is not None:
            writer.close()
    summary.seconds = time.perf_counter() - t0
    return summary


def _estimate_columns(fused: bool, flagged: bool) -> list[str]:
    """The columns :func:`estimate_rows` (and the filter, the training states' flag) add."""
    cols = [*SUMMARY_COLUMNS, "excitation", "force_z"]
    if fused:
        cols += [f"mu_fused_{k}" for k in _FUSED]
    return cols + (["beyond_training"] if flagged else [])


def _with_invalid(out: pd.DataFrame | None, chunk: LogChunk, names: list[str],
                  seconds: float = 1.0) -> pd.DataFrame:
    """Every row of the chunk, as read, with its estimates where its values were usable
    (``out``, None for none), NaN where not, and ``valid`` saying which; ``seconds``: the
    log's unit of ``t`` in seconds (the output's ``t`` is in seconds, as the rows')."""
    raw, valid = chunk.raw, chunk.valid
    full = pd.DataFrame({c: pd.to_numeric(raw[c], errors="coerce").astype(np.float64)
                         * (seconds if c == "t" else 1.0)
                         if c in ("t", "mu") else raw[c].to_numpy()
                         for c in PASS_THROUGH if c in raw.columns})
    for c in names:
        if c == "beyond_training":
            col = np.zeros(len(raw), dtype=bool)
        else:
            col = np.full(len(raw), np.nan)
        if out is not None:
            col[valid] = out[c].to_numpy()
        full[c] = col
    full["valid"] = valid
    return full


def _write(out: pd.DataFrame, tmp: Path, fmt: str, writer):
    """Write a chunk of an output in the format ``fmt`` (:data:`TABLE_OUTPUTS`) into ``tmp``
    through ``writer``, which the first chunk opens (None) and the caller closes."""
    if fmt != ".parquet":  # a CSV, compressed or not: one stream, the header once
        first = writer is None
        if first:
            writer = create_text(tmp, output_compression(fmt))
        out.to_csv(writer, header=first, index=False)
        return writer
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(out, preserve_index=False)
    if writer is None:
        writer = pq.ParquetWriter(tmp, table.schema)
    writer.write_table(table)
    return writer
