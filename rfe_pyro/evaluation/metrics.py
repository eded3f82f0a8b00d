"""Scores of probabilistic friction estimates, as pure functions on arrays.

Each posterior is described by what every family has: the log density at the truth
(``log_density``) and the CDF at the truth (``pit``, the probability integral transform).
A central interval at level c holds the truth iff |pit - 1/2| <= c/2, so coverage and
calibration need nothing else. Gaussian helpers give both for N(loc, scale).

``run_*`` computes a named result; ``check_*`` judges it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import special, stats

__all__ = [
    "gaussian_nll", "gaussian_pit", "mean_nll", "standardized_nll", "mae", "rmse",
    "crps_gaussian", "crps_quantiles", "inside", "coverage", "CalibrationResult", "run_calibration",
    "check_calibration", "CoverageSpread", "run_coverage_spread",
    "CheckResult", "LEVELS",
]

LEVELS = (0.68, 0.95, 0.99)


def gaussian_nll(y: np.ndarray, loc: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """-log N(y; loc, scale^2) per row (the paper's eq. 7)."""
    z = (np.asarray(y) - loc) / scale
    return 0.5 * np.log(2 * np.pi * np.asarray(scale) ** 2) + 0.5 * z * z


def gaussian_pit(y: np.ndarray, loc: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Phi((y - loc) / scale) per row."""
    return special.ndtr((np.asarray(y) - loc) / scale)


def mean_nll(nll: np.ndarray) -> float:
    """The paper's MSLL: the mean negative log probability of the truth (eq. 7)."""
    return float(np.mean(nll))


def standardized_nll(nll: np.ndarray, y: np.ndarray, train_mean: float,
                     train_sd: float) -> float:
    """MSLL in Rasmussen & Williams' sense: minus the loss of the trivial Gaussian
    N(train_mean, train_sd^2); negative is better than knowing only the data's spread."""
    return float(np.mean(nll - gaussian_nll(y, train_mean, train_sd)))


def mae(y: np.ndarray, estimate: np.ndarray) -> float:
    return float(np.mean(np.abs(np.asarray(estimate) - y)))


def rmse(y: np.ndarray, estimate: np.ndarray) -> float:
    return float(np.sqrt(np.mean((np.asarray(estimate) - y) ** 2)))


def crps_gaussian(y: np.ndarray, loc: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Continuous ranked probability score of N(loc, scale^2) per row (closed form)."""
    z = (np.asarray(y) - loc) / scale
    return scale * (z * (2 * special.ndtr(z) - 1) + 2 * stats.norm.pdf(z) - 1 / math.sqrt(math.pi))


def crps_quantiles(y: np.ndarray, quantiles: np.ndarray, taus: np.ndarray) -> np.ndarray:
    """CRPS per row from quantiles (N, T) at levels ``taus`` (T,): twice the mean pinball
    loss, CRPS = 2 int_0^1 rho_tau(y - F^-1(tau)) d tau (works for any posterior family)."""
    u = np.asarray(y)[:, None] - quantiles
    return 2 * np.mean(np.maximum(taus * u, (taus - 1) * u), axis=1)


def inside(pit: np.ndarray, level: float) -> np.ndarray:
    """Per row, whether its truth lies in the central ``level`` interval."""
    if not 0 < level < 1:
        raise ValueError("level must be in (0, 1)")
    return np.abs(np.asarray(pit, dtype=float) - 0.5) <= level / 2


def coverage(pit: np.ndarray, level: float) -> float:
    """Share of rows whose truth lies in the central ``level`` interval."""
    return float(np.mean(inside(pit, level)))


@dataclass(frozen=True)
class CalibrationResult:
    """Empirical against nominal coverage of central intervals, and a uniformity test of
    the PIT (Kolmogorov-Smirnov; with many rows it rejects small miscalibration, so the
    coverage error is the practical measure)."""

    nominal: np.ndarray
    empirical: np.ndarray
    max_abs_error: float
    coverage: dict[float, float]
    ks_statistic: float
    ks_pvalue: float
    n: int


def run_calibration(pit: np.ndarray, levels: np.ndarray | None = None) -> CalibrationResult:
    """Coverage at every nominal level (default 1 %, 2 %, ..., 99 %)."""
    pit = np.asarray(pit, dtype=float)
    if pit.ndim != 1 or len(pit) == 0:
        raise ValueError("pit must be a non-empty 1-D array")
    if np.any((pit < 0) | (pit > 1)) or not np.all(np.isfinite(pit)):
        raise ValueError("pit values must lie in [0, 1]")
    nominal = np.arange(1, 100) / 100 if levels is None else np.asarray(levels, dtype=float)
    central = np.abs(pit - 0.5) * 2  # the smallest central level holding the truth
    emp = np.array([np.mean(central <= c) for c in nominal])
    ks = stats.kstest(pit, "uniform")
    return CalibrationResult(
        nominal=nominal, empirical=emp, max_abs_error=float(np.max(np.abs(emp - nominal))),
        coverage={lv: coverage(pit, lv) for lv in LEVELS}, ks_statistic=float(ks.statistic),
        ks_pvalue=float(ks.pvalue), n=len(pit))


#: bootstrap resamples of the groups (test runs) behind a coverage's spread
SPREAD_DRAWS = 2000


@dataclass(frozen=True)
class CoverageSpread:
    """How much a coverage moves with the groups (test runs) its rows came from: rows of
    one run share their friction and manoeuvre, so the runs, not the rows, are the
    independent units. ``sd`` and the 95 % ``interval`` per level, over bootstrap
    resamples of the groups."""

    sd: dict[float, float]
    interval: dict[float, tuple[float, float]]
    groups: int
    draws: int


def run_coverage_spread(pit: np.ndarray, groups: np.ndarray, levels=LEVELS,
                        draws: int = SPREAD_DRAWS, seed: int = 0) -> CoverageSpread:
    """Coverage at ``levels`` over ``draws`` resamples (with replacement) of the ``groups``
    (one label per row), each resample's coverage its rows' share inside the interval."""
    pit = np.asarray(pit, dtype=float)
    groups = np.asarray(groups)
    if pit.shape != groups.shape or pit.ndim != 1 or len(pit) == 0:
        raise ValueError("pit and groups must be 1-D arrays of the same, non-zero length")
    if draws < 2:
        raise ValueError("draws must be >= 2")
    _, inv = np.unique(groups, return_inverse=True)
    k = int(inv.max()) + 1
    sizes = np.bincount(inv, minlength=k).astype(float)
    pick = np.random.default_rng(seed).integers(0, k, size=(draws, k))
    sd, interval = {}, {}
    for lv in levels:
        hits = np.bincount(inv, weights=inside(pit, lv).astype(float), minlength=k)
        boots = hits[pick].sum(1) / sizes[pick].sum(1)
        sd[lv] = float(boots.std())
        lo, hi = np.quantile(boots, [0.025, 0.975])
        interval[lv] = (float(lo), float(hi))
    return CoverageSpread(sd, interval, k, draws)


@dataclass(frozen=True)
class CheckResult:
    passed: bool
    message: str


def check_calibration(result: CalibrationResult, tolerance: float = 0.03) -> CheckResult:
    """Pass when every 68 / 95 / 99 % interval covers within ``tolerance`` of nominal."""
    bad = {lv: c for lv, c in result.coverage.items() if abs(c - lv) > tolerance}
    if not bad:
        return CheckResult(True, f"coverage within {tolerance:.0%} of nominal at "
                           + ", ".join(f"{lv:.0%}" for lv in LEVELS))
    worst = ", ".join(f"{lv:.0%} interval holds {c:.1%}" for lv, c in bad.items())
    kind = ("over-confident" if all(c < lv for lv, c in bad.items())
            else "under-confident" if all(c > lv for lv, c in bad.items()) else "miscalibrated")
    return CheckResult(False, f"{kind}: {worst} (tolerance {tolerance:.0%})")
