"""Fusion over time: a Bayesian filter over mu on a 1-D grid, per wheel or per vehicle.

Each sample's measurement update is its likelihood term q(mu | F) / p(mu) (the amortized
posterior divided by the population prior it was trained under), exact on the grid for any
guide family. Between updates mu follows a random walk (``drift``, sd of mu per sqrt(second))
and with rate ``hazard`` per second jumps to a fresh draw from the prior (a change point:
a new road patch), so the filter forgets at a stated speed:

    p_t(mu) ~ [(1 - h) (K_dt * p_{t-1})(mu) + h p(mu)] * q(mu | F_t) / p(mu),
    h = 1 - exp(-hazard * dt), K_dt = N(0, drift^2 dt).

Consecutive samples of one road share their errors (the learned tire's misfit, the slip
sensors' bias), which no product of per-sample terms can average out. Two settings model it:
``temper`` discounts each term (the effective share of independent samples at
``temper_rate_hz`` samples a second; at another rate it scales with the sequence's step, so
that the evidence gathered per second does not grow with the logger's rate), and ``floor``
is the sd of an error b ~ N(0, floor^2) common to the terms of a stretch: they measure
mu + b, so the filter tracks mu + b and the reported posterior of mu is the filtered density
convolved with N(0, floor^2) (the filter's own state is not widened, so b is not counted
twice). :func:`rfe_pyro.inference.fusion_fit.run_fusion_fit` chooses both, and the process
settings, by the fused log score on runs the estimator was not trained on.

The process step is applied once per ``block`` samples (at 100 Hz, 8 samples = 80 ms) and
spans the time since the last step (a block's rows are taken at its first row's time), so
the block sets the process's time resolution and not its rates; within a block every row
gets the posterior after its own and the earlier samples, so no row sees the future. Where
one filter takes several wheels, each wheel's own step sets its samples' weight
(:func:`source_steps`). Any miscalibration of the per-sample q compounds over many samples: compare
the fused coverage with the per-sample one (``rfe estimate`` reports both).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from rfe_pyro.data.validation import source_diffs
from rfe_pyro.fields import check_kinds

__all__ = ["FusionConfig", "FilterState", "fuse", "filtered", "sample_step", "source_steps",
           "FUSION_TAUS", "BLOCK",
           "FILTER_VERSION"]

#: quantile levels of the fused posterior written per row
FUSION_TAUS = (0.05, 0.5, 0.95)
#: samples per process step of the filter by default (at 100 Hz, 80 ms)
BLOCK = 8
#: the filter a fusion fit's settings are for, recorded in ``rfe fusion-fit``'s file (2 since
#: stop 56: each process step spans the time since the last; before, a block's own time was
#: left out)
FILTER_VERSION = 2


@dataclass(frozen=True)
class FusionConfig:
    """``drift``: random-walk sd of mu per sqrt(s); ``hazard``: change points per second;
    ``temper``: power on each sample's likelihood term (1: samples independent given mu;
    below 1 discounts the evidence of consecutive samples whose errors are correlated);
    ``floor``: sd of the error shared by a stretch's samples (added to the reported
    posterior, not to the filter's state); ``block``: samples per process step; ``grid``:
    points on [low, high]; ``rate_hz``: the sample rate assumed when a log has no time
    column ``t``; ``temper_rate_hz``: the rate at which ``temper`` is the share of
    independent samples (:meth:`term_power`)."""

    # defaults chosen by `rfe fusion-fit`'s covering rule on the *validation* runs of the two
    # paper-scale default runs (continuous friction, seeds 0 and 1): the best worst-seed log
    # score among settings covering at least 50 / 90 % on both (91.8 / 91.3 % at 90 %); the
    # test maneuvers stay unseen. A fit for the run at hand (rfe fusion-fit) beats them.
    # Chosen as drift 0.01 and hazard 5 by the filter before stop 56, which processed one
    # sample's step per block of BLOCK samples (one in eight of a wheel's): these are the
    # same settings in the units the filter keeps now (the same fused answers per wheel, to
    # 1e-13, at any sample rate)
    drift: float = 0.01 / math.sqrt(BLOCK)
    hazard: float = 5.0 / BLOCK
    temper: float = 0.03
    floor: float = 0.02
    block: int = BLOCK
    #: 481 points on [0, 1.5]: steps of 0.003; a fused posterior narrower than about two
    #: steps is resolved poorly (its intervals shrink to the grid), so raise it for long
    #: untempered fusion
    grid: int = 481
    low: float = 0.0
    high: float = 1.5
    rate_hz: float = 100.0
    #: the rate the defaults were chosen at (the paper's 100 Hz): a 1 kHz log tempered per
    #: sample as a 100 Hz one gathered ten times the evidence a second (the demo's run on
    #: its test maneuvers simulated at 1 kHz: fused 90 % coverage 78.4 % against 97.5 % at
    #: 100 Hz, the fused median sd 0.042 against 0.117)
    temper_rate_hz: float = 100.0

    def __post_init__(self) -> None:
        check_kinds(self)  # a value of another kind, NaN or infinity, named before compared
        if self.drift < 0 or self.hazard < 0 or self.floor < 0:
            raise ValueError("drift, hazard and floor must be >= 0")
        if not 0 < self.temper <= 1:
            raise ValueError("temper must be in (0, 1]")
        if self.block < 1 or self.grid < 11:
            raise ValueError("block must be >= 1 and grid >= 11")
        if not self.low < self.high or self.rate_hz <= 0 or self.temper_rate_hz <= 0:
            raise ValueError("fusion needs low < high, rate_hz > 0 and temper_rate_hz > 0")

    def term_power(self, step: float | None) -> float:
        """The power on each term of a sequence sampled every ``step`` seconds: ``temper``
        times the step in units of 1 / ``temper_rate_hz`` (to 3 significant digits, so that
        a logger's clock jitter changes nothing; exactly ``temper`` at that rate), at most
        1; ``temper`` where the step is not known yet (None)."""
        if step is None:
            return self.temper
        return min(1.0, self.temper * float(f"{step * self.temper_rate_hz:.3g}"))

    def points(self) -> np.ndarray:
        return _points(self).copy()

    def floor_weights(self) -> np.ndarray | None:
        """The N(0, floor^2) kernel on the grid's steps, cut at 6 sd (2 h + 1 weights, the
        middle one at lag 0); None for floor 0."""
        w = _floor_weights(self)
        return None if w is None else w.copy()

    def floor_kernel(self) -> np.ndarray | None:
        """The same convolution as a (G, G) matrix: row i spreads grid point i (mass past the
        grid's ends is dropped, the densities renormalized after); None for floor 0."""
        w = self.floor_weights()
        if w is None:
            return None
        h = len(w) // 2
        lag = np.arange(self.grid)[None, :] - np.arange(self.grid)[:, None]
        return np.where(np.abs(lag) <= h, w[np.clip(lag + h, 0, len(w) - 1)], 0.0)


# the grid and the floor's kernel, once per configuration: a real-time call filters one
# row, where building them was a third of the filter's time (read-only: callers get copies)
@lru_cache(maxsize=16)
def _points(config: FusionConfig) -> np.ndarray:
    g = np.linspace(config.low, config.high, config.grid)
    g.flags.writeable = False
    return g


@lru_cache(maxsize=16)
def _floor_weights(config: FusionConfig) -> np.ndarray | None:
    if config.floor == 0:
        return None
    g = _points(config)
    spacing = g[1] - g[0]
    h = min(int(np.ceil(6 * config.floor / spacing)), config.grid - 1)  # no lag past the grid
    w = np.exp(-0.5 * (np.arange(-h, h + 1) * spacing / config.floor) ** 2)
    w.flags.writeable = False
    return w


@dataclass
class FilterState:
    """The filtered log density on the grid after the last sample, that sample's time, the
    time of the last process step (its block's first sample: the next step spans the time
    since), the number of samples seen and the rows of the last block so far (so a sequence
    split into chunks anywhere is filtered exactly as in one pass), and the sequence's step
    (:func:`sample_step` of its first rows with one; None before)."""

    log_post: np.ndarray
    t: float
    t_process: float
    count: int
    in_block: int
    step: float | None


def sample_step(t: np.ndarray, sources: np.ndarray | None = None) -> float | None:
    """A sequence's step between samples: the median of :func:`source_steps`, None without
    one."""
    steps = source_steps(t, sources)
    return float(np.median(steps)) if steps.size else None


def source_steps(t: np.ndarray, sources: np.ndarray | None = None) -> np.ndarray:
    """A sequence's steps above zero between samples (``t`` in time order): each source's
    own where ``sources`` gives one per row (integer codes: the wheels that ``--fuse
    vehicle`` puts in one filter), so that four wheels sampled in turn, a quarter step
    apart, weigh as four sampled together (measured on the demo's run over its test
    maneuvers per vehicle, the wheels a quarter step apart: the sequence's own step gave
    each sample a quarter of its weight, fused MAE 0.060 against 0.051, stop 55's filter)."""
    steps = source_diffs(t, sources)
    return steps[steps > 0]


def _normalize(logp: np.ndarray) -> np.ndarray:
    m = logp.max(-1, keepdims=True)
    p = np.exp(logp - m)
    return p / p.sum(-1, keepdims=True)


def _predict(p: np.ndarray, prior: np.ndarray, dt: float, config: FusionConfig,
             spacing: float) -> np.ndarray:
    """The process step on a normalized density ``p``: random walk, then the hazard mix."""
    sd = config.drift * np.sqrt(max(dt, 0.0)) / spacing  # in grid steps
    if sd >= 1.0:
        # past the grid's width the kernel meets only mass that is dropped (and its sum
        # cancels in the renormalization): a walk wider than the grid in one step is cut there
        half = min(int(np.ceil(4 * sd)), len(p) - 1)
        k = np.exp(-0.5 * (np.arange(-half, half + 1) / sd) ** 2)
        k = k / k.sum()
    elif sd > 0:  # under one step: the 3-point kernel of the same variance (never skipped)
        a = 0.5 * sd * sd
        k = np.array([a, 1 - 2 * a, a])
    else:
        k = None
    if k is not None:
        if len(k) > len(p):  # mode "same" would keep the kernel's length
            p = np.convolve(p, k)[len(k) // 2:len(k) // 2 + len(p)]
        else:
            p = np.convolve(p, k, mode="same")
        p = p / p.sum()  # mass pushed past the grid's ends is dropped, then renormalized
    h = 1.0 - np.exp(-config.hazard * max(dt, 0.0))
    return (1 - h) * p + h * prior


def _summaries(p: np.ndarray, grid: np.ndarray, weights: np.ndarray | None = None,
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean, sd and FUSION_TAUS quantiles (linear interpolation of the CDF) per row of p,
    after the shared error's convolution by ``weights`` (FusionConfig.floor_weights) if
    given: banded, 3x faster than the (G, G) matrix product it equals."""
    if weights is not None:
        from scipy.ndimage import correlate1d

        p = correlate1d(p, weights, axis=1, mode="constant")
        p = p / p.sum(-1, keepdims=True)
    mean = p @ grid
    sd = np.sqrt(np.maximum(p @ grid**2 - mean**2, 0))
    cdf = np.cumsum(p, -1)
    taus = np.array(FUSION_TAUS)
    # the levels side by side (n, levels) after each one's count: the same values as level
    # by level, in a third of the calls (a real-time call has one row, where numpy's cost
    # per call is the time), with the large temporaries a level's, as before
    i = np.stack([(cdf < tau).sum(-1) for tau in FUSION_TAUS], -1)
    i = np.minimum(np.maximum(i, 1), len(grid) - 1)
    rows = np.arange(len(p))[:, None]
    c0, c1 = cdf[rows, i - 1], cdf[rows, i]
    w = np.minimum(np.maximum((taus - c0) / np.maximum(c1 - c0, 1e-300), 0), 1)
    qs = grid[i - 1] + w * (grid[i] - grid[i - 1])
    return mean, sd, qs


#: rows filtered per piece: its arrays stay in cache (whole chunks of 65k rows x 241 points
#: spent most of their time allocating and touching memory)
_PIECE = 4096


def fuse(log_lik: np.ndarray, t: np.ndarray, log_prior: np.ndarray, config: FusionConfig,
         state: FilterState | None = None, sources: np.ndarray | None = None,
         ) -> tuple[dict[str, np.ndarray], FilterState]:
    """Filter one sequence (rows in time order): ``log_lik`` (n, G) each sample's log
    q(mu | F) - log p(mu) on ``config.points()``, ``t`` (n,) seconds, ``log_prior`` (G,).
    ``state`` carries the filter from an earlier chunk of the same sequence; ``sources``
    (n,) integer codes of the rows' sources (wheels) whose own steps fix the sequence's
    (:func:`source_steps`; None: one source). Returns per row
    ``mean``, ``sd``, ``q05``, ``q50``, ``q95`` (of mu: the floor's error added) and the state
    after the last row."""
    grid, weights = _points(config), _floor_weights(config)
    parts = []
    for _, post, after in filtered(log_lik, t, log_prior, config, state, sources):
        mean, sd, qs = _summaries(post, grid, weights)
        out = {"mean": mean, "sd": sd}
        for j, tau in enumerate(FUSION_TAUS):
            out[f"q{round(100 * tau):02d}"] = qs[:, j]
        parts.append(out)
        state = after
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}, state


def filtered(log_lik: np.ndarray, t: np.ndarray, log_prior: np.ndarray, config: FusionConfig,
             state: FilterState | None = None, sources: np.ndarray | None = None,
             ) -> Iterator[tuple[int, np.ndarray, FilterState]]:
    """One sequence's filtered densities (rows, G) of mu + b, before the floor's convolution,
    in pieces: yields ``(first_row, densities, state after the piece)`` (``sources`` as for
    :func:`fuse`)."""
    for i in range(0, max(len(log_lik), 1), _PIECE):
        post, state = _filter_piece(log_lik[i:i + _PIECE], t[i:i + _PIECE], log_prior,
                                    config, state,
                                    None if sources is None else sources[i:i + _PIECE])
        yield i, post, state


def _filter_piece(log_lik: np.ndarray, t: np.ndarray, log_prior: np.ndarray,
                  config: FusionConfig, state: FilterState | None,
                  sources: np.ndarray | None) -> tuple[np.ndarray, FilterState]:
    grid = _points(config)
    spacing = grid[1] - grid[0]
    prior = _normalize(log_prior)
    if state is None:
        p, t_prev, seen, step = prior, float(t[0]) if len(t) else 0.0, 0, None
    else:
        p, t_prev, seen, step = (_normalize(state.log_post), state.t_process, state.count,
                                 state.step)
    if step is None:  # fixed by the sequence's first rows with a step, then carried
        step = sample_step(t, sources)
    power = config.term_power(step)
    n, b = len(log_lik), config.block
    if n == 0:
        return np.empty((0, len(grid))), state if state is not None else FilterState(
            np.log(np.maximum(prior, 1e-300)), t_prev, t_prev, 0, 0, step)
    # rows of an unfinished block of the previous chunk (no process step before them)
    lead = 0 if state is None else state.in_block
    starts = _block_starts(t, b, lead, step, None if state is None else state.t)
    carried = not starts.size or starts[0] > 0  # row 0 goes on with that block
    edges = np.r_[0, starts, n] if carried else np.r_[starts, n]
    nb = len(edges) - 1
    # the running sums within each block, in one vectorized pass: block k's rows in row k
    # of a (blocks, b) array, zeros after them (a block has at most b rows)
    block = np.searchsorted(edges, np.arange(n), side="right") - 1
    within = np.zeros((nb, b, len(grid)))
    within[block, np.arange(n) - edges[block]] = power * log_lik if power != 1 else log_lik
    for j in range(1, b):  # b - 1 adds over all blocks (numpy's cumsum on axis 1 is slow)
        within[:, j] += within[:, j - 1]
    post = np.empty((n, len(grid)))  # every row's filtered density
    for k in range(nb):
        lo, hi = int(edges[k]), int(edges[k + 1])
        if k > 0 or not carried:
            # the process over the time since the last step: the block's rows are taken at
            # its first row's time, so no time between samples goes unprocessed (measured on
            # the demo's run over its test maneuvers at 100 Hz: stepping from the previous
            # block's last row instead processed one step in eight, the fused median sd 0.117
            # against 0.206 with a step per sample at the same settings)
            p = _predict(p, prior, float(t[lo]) - t_prev, config, spacing)
            t_prev = float(t[lo])
        # the block's rows: its starting density times the running product of their terms
        post[lo:hi] = _normalize(np.log(np.maximum(p, 1e-300)) + within[k, :hi - lo])
        p = post[hi - 1]
    # the rows of the last block: with no block started here, the previous chunk's block
    in_block = n - int(edges[-2]) + (lead if not starts.size else 0)
    return post, FilterState(np.log(np.maximum(p, 1e-300)), float(t[-1]), t_prev, seen + n,
                             in_block, step)


def _block_starts(t: np.ndarray, b: int, lead: int, step: float | None,
                  t_last: float | None) -> np.ndarray:
    """The rows of a chunk (times ``t``) that start a block, where the process steps: every
    ``b`` rows counted on from the previous chunk's unfinished block (``lead`` rows, the
    last at ``t_last``), and the first row after a pause (a step between rows longer than
    a block's span, ``b`` sample steps), which starts its own: a block's rows are taken at
    its first row's time, and a drive paused within a block had fused the rows after the
    pause with the road before it, unforgotten until the next block."""
    n = len(t)
    forced = np.empty(0, dtype=np.int64)
    if step is not None and n:
        gaps = np.diff(np.r_[t[0] if t_last is None else t_last, t])
        forced = np.flatnonzero(gaps > b * step)
    starts: list[int] = []
    begin, offset = 0, lead
    for f in [*forced.tolist(), n]:
        starts.extend(range(begin + (b - offset) % b, f, b))
        begin, offset = f, 0
    return np.asarray(starts, dtype=np.int64)
