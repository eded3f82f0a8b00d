"""Choosing the fusion filter's settings on data with a known friction: a grid of temper x
drift x hazard x floor, each scored by the fused posterior's mean log density at the true mu
(a proper score, so it rewards calibrated intervals as much as a close mean), with its
coverage and MAE beside it.

The rule (``RULES``): "covering" (the default) takes the best log score among the settings
whose fused 50 % and 90 % intervals cover at least nominal on the fitting rows (plus
``margin`` binomial standard errors over the sequences), and the best log score overall only
when none does; "log_score" takes the best overall. The fitting rows are a few roads (a
run's validation runs: 10 runs, 40 wheel sequences at paper scale) and the roads it is used
on differ. Measured on the held-out test maneuvers of the paper-scale default runs (two
seeds each, docs/results.md "fusion continuous" / "fusion discrete"), 90 % coverage: best
log score 86.9 / 76.2 % (continuous), 73.8 / 73.0 % (discrete); covering 86.9 / 88.8 and
78.2 / 80.1 %; covering with margin 1: 95.7 / 95.3 and 89.1 / 88.4 %; the built-in
settings, chosen by the covering rule over two runs' validation runs at once: 89.4 / 89.5
and 89.1 / 89.8 %.

``run_fusion_fit`` computes; :func:`check_fusion_fit` judges the chosen setting's coverage.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from torch import nn

from rfe_pyro.data.tensors import held_out_runs, run_codes
from rfe_pyro.data.validation import (
    DataError,
    check_time_order,
    check_time_repeats,
    check_time_step,
)
from rfe_pyro.fields import check_kinds
from rfe_pyro.inference.estimate import (
    FUSE_BY,
    alike_names,
    estimate_rows,
    log_prior_on,
    sequence_rows,
    sequences,
    source_codes,
)
from rfe_pyro.inference.fusion import BLOCK, FusionConfig, filtered
from rfe_pyro.inference.log_warnings import alike_text

#: how the setting is chosen from the scored grid (see the module's docstring)
RULES = ("covering", "log_score")

__all__ = ["RULES", "FusionCandidates", "FusionScore", "FusionFit", "Sequence", "log_sequences",
           "validation_log", "run_fusion_fit", "check_fusion_fit", "score_fusion", "fit_for_run",
           "read_fusion_fit", "choose_setting", "setting", "coverage_se", "FIT_MIN_ROWS"]


@dataclass(frozen=True)
class FusionCandidates:
    """The values tried for each setting (every combination is scored)."""

    temper: tuple[float, ...] = (0.01, 0.03, 0.1, 0.3, 1.0)
    # the grid of the fits before stop 56 (drift 0.01-0.3, hazard 0.05-20), whose filter
    # processed one sample's step per block of BLOCK: in the units the filter keeps now, the
    # same settings (so those fits' figures stand for wheels fused one by one)
    drift: tuple[float, ...] = tuple(d / math.sqrt(BLOCK) for d in (0.01, 0.03, 0.1, 0.3))
    hazard: tuple[float, ...] = tuple(h / BLOCK for h in (0.05, 0.2, 1.0, 5.0, 20.0))
    floor: tuple[float, ...] = (0.0, 0.02, 0.04, 0.07, 0.1, 0.15)

    def __post_init__(self) -> None:
        check_kinds(self)  # a value of another kind is named before it is compared
        for name in ("temper", "drift", "hazard", "floor"):
            values = getattr(self, name)
            if not values:
                raise ValueError(f"fusion fit: no candidate values for {name}")
        for t, d, h, f in itertools.product(self.temper, self.drift, self.hazard, self.floor):
            FusionConfig(temper=t, drift=d, hazard=h, floor=f)  # refuses a bad value

    def __len__(self) -> int:
        return len(self.temper) * len(self.drift) * len(self.hazard) * len(self.floor)


@dataclass(frozen=True)
class FusionScore:
    """One setting's figures over every scored row: mean log density of the fused posterior
    at the true mu, central-interval coverage at 50 % and 90 %, MAE of the fused mean."""

    temper: float
    drift: float
    hazard: float
    floor: float
    log_score: float
    coverage_50: float
    coverage_90: float
    mae: float


@dataclass(frozen=True)
class FusionFit:
    """The chosen setting, every setting's score, what they were scored on, the rule, whether
    any setting covered (``covered``; False: the rule fell back to the best log score), and
    the per-sample figures of the same rows for comparison."""

    best: FusionConfig
    scores: tuple[FusionScore, ...]
    rows: int
    sequences: int
    per_sample: dict = field(default_factory=dict)
    rule: str = "covering"
    covered: bool = True
    margin: float = 0.0

    def to_dict(self) -> dict:
        return {"best": asdict(self.best), "rule": self.rule, "covered": self.covered,
                "margin": self.margin,
                "rows": self.rows, "sequences": self.sequences,
                "per_sample": self.per_sample, "scores": [asdict(s) for s in self.scores]}

    @classmethod
    def from_dict(cls, d: dict) -> FusionFit:
        return cls(FusionConfig(**d["best"]), tuple(FusionScore(**s) for s in d["scores"]),
                   int(d["rows"]), int(d["sequences"]), dict(d.get("per_sample", {})),
                   str(d["rule"]), bool(d["covered"]),
                   float(d.get("margin", 0.0)))  # fits written before the margin used 0

    def best_score(self) -> FusionScore:
        b = self.best
        return next(s for s in self.scores if (s.temper, s.drift, s.hazard, s.floor)
                    == (b.temper, b.drift, b.hazard, b.floor))


@dataclass(frozen=True)
class Sequence:
    """One filtered sequence: per-sample log terms (n, G), times (n,), the truth (n,; NaN on a
    row that is filtered but not scored) and
    the rows' sources (integer codes of their wheels where one filter takes several, each
    at its own step: :func:`~rfe_pyro.inference.fusion.source_steps`; None: one)."""

    log_lik: np.ndarray
    t: np.ndarray
    mu: np.ndarray
    sources: np.ndarray | None = None


def validation_log(train: pd.DataFrame, config: dict) -> pd.DataFrame:
    """The rows of the runs a training held out for validation (its ``train`` config's
    ``val_fraction`` and ``seed``, split as :meth:`TireData.split_runs` does): runs the
    estimator never learned from, so the fusion is fitted on roads it has not seen."""
    frac = float(config.get("val_fraction", 0.0))
    if not 0 < frac < 1:
        raise ValueError("the run held out no validation runs (val_fraction 0); give a log "
                         "with the true mu that it was not trained on")
    if "run_id" not in train:
        raise ValueError("the training data has no run_id column, so its validation runs "
                         "cannot be told; give a log with the true mu that it was not "
                         "trained on")
    codes = run_codes(train["run_id"])  # as TireData.from_frame gives them to the split
    if len(np.unique(codes)) < 2:
        raise ValueError("the training data has one run; give a validation log")
    # the fit's rule: with labelled rows, the runs held out are runs with labels
    mu = (torch.tensor(train["mu"].to_numpy(np.float64))
          if float(config.get("labelled_fraction", 0.0)) > 0 and "mu" in train else None)
    val_runs = held_out_runs(torch.as_tensor(codes), frac, int(config["seed"]), mu).numpy()
    return train[np.isin(codes, val_runs)].reset_index(drop=True)


def log_sequences(model: nn.Module, guide: nn.Module, df: pd.DataFrame,
                  observe: tuple[str, ...], grid: np.ndarray, fuse: str = "wheel",
                  rate_hz: float = 100.0, sort: bool = False) -> tuple[list[Sequence], dict]:
    """``df``'s rows (with ``mu``) as filtered sequences grouped like ``rfe estimate --fuse``,
    and the per-sample MAE and 90 % coverage of the same rows. A sequence whose ``t`` goes
    back is refused as ``rfe estimate`` refuses it (a log of runs one after another, without
    run ids, sorted by t would be fused as one interleaved road), unless ``sort`` (rows
    whose order is not a log's: a training table's) puts each sequence in time order."""
    if "mu" not in df.columns or not np.isfinite(df["mu"].to_numpy()).any():
        raise ValueError("fitting the fusion needs the true mu on the rows it scores")
    if FUSE_BY[fuse] is None:
        raise ValueError("fuse 'none' has nothing to fit")
    model.eval()
    guide.eval()
    out, log_lik = estimate_rows(model, guide, df, observe, grid)
    y = df["mu"].to_numpy()
    ok = np.isfinite(y)  # a row without mu is filtered (its evidence is real), not scored
    per_sample = {"mae": float(np.abs(out["mu_mean"].to_numpy() - y)[ok].mean()),
                  "coverage_90": float(((out["mu_q05"] <= y) & (y <= out["mu_q95"]))[ok]
                                       .mean())}
    keys, groups = sequences(df, FUSE_BY[fuse])
    if alike := alike_names(dict.fromkeys(groups, tuple(keys))):
        raise DataError(f"fitting the fusion: {alike_text(alike, 'would be fitted')}")
    seqs = []
    wheels = (df["wheel"].to_numpy() if fuse == "vehicle" and "wheel" in df.columns
              else None)
    for key, idx in groups.items():
        t = (df["t"].to_numpy()[idx] if "t" in df.columns
             else np.arange(len(idx)) / rate_hz)
        if sort:
            order = np.argsort(t, kind="stable")
            idx, t = idx[order], t[order]
        rows = sequence_rows(keys, key)
        sources = None if wheels is None else source_codes(wheels[idx])
        check_time_order(t, rows)
        if "t" in df.columns:
            if fuse != "vehicle" or sources is not None:  # one source a row
                check_time_repeats(t, rows, sources, log_lik[idx])
            check_time_step(t, rows)
        seqs.append(Sequence(log_lik[idx], t, y[idx], sources))
    return seqs, per_sample


def _floor_tables(config: FusionConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                 np.ndarray]:
    """For the reported density p' = (p K) / sum(p K): K, its row sums, its cumulative sums
    along the grid and K @ grid, so that p' at a point, its CDF and mean are O(G) per row."""
    g = config.points()
    k = config.floor_kernel()
    if k is None:
        k = np.eye(len(g))
    return k, k.sum(1), np.cumsum(k, 1), k @ g


def score_fusion(seqs: list[Sequence], log_prior: np.ndarray, config: FusionConfig,
                 floors: tuple[float, ...]) -> list[FusionScore]:
    """Score ``config`` with each of ``floors`` (the filter runs once: the floor only widens
    what is reported). The density, CDF and quantiles are those ``fuse`` reports: the CDF is
    linear between grid points, so the density at mu is the mass of its grid cell over the
    spacing and mu lies in the central c interval iff its PIT is within c / 2 of 0.5."""
    grid = config.points()
    spacing = grid[1] - grid[0]
    tables = [_floor_tables(replace(config, floor=f)) for f in floors]
    sums = np.zeros((len(floors), 4))  # log score, inside 50 %, inside 90 %, abs error
    rows = 0
    for seq in seqs:
        for i, post, _ in filtered(seq.log_lik, seq.t, log_prior, config,
                                   sources=seq.sources):
            y = seq.mu[i:i + len(post)]
            if not (ok := np.isfinite(y)).all():  # rows without mu: filtered, not scored
                post, y = post[ok], y[ok]
            j1 = np.clip(np.searchsorted(grid, y), 1, len(grid) - 1)
            w = np.clip((y - grid[j1 - 1]) / spacing, 0, 1)
            for f, (k, ksum, kcum, kg) in enumerate(tables):
                norm = post @ ksum
                cell = np.einsum("ng,gn->n", post, k[:, j1]) / norm
                cdf = np.einsum("ng,gn->n", post, kcum[:, j1 - 1]) / norm + w * cell
                mean = post @ kg / norm
                sums[f] += (np.log(np.maximum(cell / spacing, 1e-300)).sum(),
                            (np.abs(cdf - 0.5) <= 0.25).sum(), (np.abs(cdf - 0.5) <= 0.45).sum(),
                            np.abs(mean - y).sum())
            rows += len(post)
    n = max(rows, 1)
    return [FusionScore(config.temper, config.drift, config.hazard, f, sums[j, 0] / n,
                        sums[j, 1] / n, sums[j, 2] / n, sums[j, 3] / n)
            for j, f in enumerate(floors)]


def run_fusion_fit(seqs: list[Sequence], log_prior: np.ndarray,
                   candidates: FusionCandidates = FusionCandidates(),
                   base: FusionConfig | None = None, per_sample: dict | None = None,
                   rule: str = "covering", margin: float = 0.0, on_config=None) -> FusionFit:
    """Score every candidate setting on ``seqs`` and choose one by ``rule`` (``RULES``); the
    remaining settings (block, grid) are ``base``'s; ``margin``: see :func:`choose_setting`.
    ``on_config()`` is called after each filter setting (progress)."""
    base = FusionConfig() if base is None else base
    if not 0 <= margin < math.inf:  # NaN fails too
        raise ValueError(f"fusion fit: margin must be a finite number >= 0, got {margin}")
    if not seqs:
        raise ValueError("fusion fit: no sequences to score")
    if rule not in RULES:
        raise ValueError(f"fusion fit: rule must be one of {', '.join(RULES)}, got {rule!r}")
    scores = []
    for t, d, h in itertools.product(candidates.temper, candidates.drift, candidates.hazard):
        cfg = replace(base, temper=t, drift=d, hazard=h, floor=0.0)
        scores += score_fusion(seqs, log_prior, cfg, candidates.floor)
        if on_config is not None:
            on_config()
    scored = [int(np.isfinite(s.mu).sum()) for s in seqs]  # what the scores were taken on
    fitting = sum(n > 0 for n in scored)  # the sequences with a row scored
    best, covered = choose_setting(scores, rule, margin, fitting)
    return FusionFit(setting(base, best), tuple(scores), sum(scored), fitting,
                     dict(per_sample or {}), rule, covered, margin)


def choose_setting(scores: list[FusionScore] | tuple[FusionScore, ...], rule: str,
                   margin: float = 0.0, sequences: int = 1) -> tuple[FusionScore, bool]:
    """The score ``rule`` picks and whether any setting covered. "covering" asks each level
    c of coverage >= c + margin * sqrt(c (1 - c) / sequences): ``margin`` binomial standard
    errors over the fitting sequences (the independent units), against the winner's curse of
    picking the sharpest setting that covers on a few roads."""
    def need(c: float) -> float:
        return c + margin * coverage_se(c, sequences)

    covering = [s for s in scores if s.coverage_50 >= need(0.5) and s.coverage_90 >= need(0.9)]
    pool = covering if rule == "covering" and covering else scores
    return max(pool, key=lambda s: s.log_score), bool(covering)


def setting(base: FusionConfig, score: FusionScore) -> FusionConfig:
    """``base`` with the scored setting's temper, drift, hazard and floor."""
    return replace(base, temper=score.temper, drift=score.drift, hazard=score.hazard,
                   floor=score.floor)


#: fewer rows than this (10 s of one wheel at 100 Hz) and a fit's choice is noise: its
#: settings are rates per second that a few seconds of samples cannot tell apart
FIT_MIN_ROWS = 1000


def coverage_se(coverage: float, sequences: int) -> float:
    """The binomial standard error of a fused coverage over ``sequences`` (the independent
    units: rows of one road are correlated), as :func:`choose_setting`'s margin counts it."""
    return float(np.sqrt(coverage * (1 - coverage) / max(sequences, 1)))


def check_fusion_fit(score: FusionScore, tolerance: float = 0.05) -> bool:
    """Whether a setting's fused 50 % and 90 % intervals cover within ``tolerance`` of
    nominal (rows of one road are correlated, so a few roads make this coarse)."""
    return abs(score.coverage_50 - 0.5) <= tolerance and abs(score.coverage_90 - 0.9) <= tolerance


def fit_for_run(model: nn.Module, guide: nn.Module, df: pd.DataFrame,
                observe: tuple[str, ...], fuse: str = "wheel",
                candidates: FusionCandidates = FusionCandidates(),
                base: FusionConfig | None = None, rule: str = "covering",
                margin: float = 0.0, on_config=None, sort: bool = False) -> FusionFit:
    """``log_sequences`` then ``run_fusion_fit`` with the model's population prior."""
    base = FusionConfig() if base is None else base
    grid = base.points()
    seqs, per = log_sequences(model, guide, df, observe, grid, fuse, base.rate_hz, sort)
    return run_fusion_fit(seqs, log_prior_on(model, grid), candidates, base, per, rule,
                          margin, on_config)


def read_fusion_fit(path: str | Path) -> FusionFit:
    """A fit written by ``rfe fusion-fit`` (JSON)."""
    import json

    return FusionFit.from_dict(json.loads(Path(path).read_text()))
