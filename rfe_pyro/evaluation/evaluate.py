"""Evaluation of a fitted estimator against the paper's measures and the references.

``evaluate`` scores, on the same rows: the amortized posterior (MSLL, MAE, RMSE, CRPS,
coverage and calibration of mu; coverage of each force under the tire model's predictive at
the true friction), the deterministic baseline (MAE, RMSE), and, where the simulator's truth
is known, the noisy-input oracle, the clean oracle and the paper's discrete Bayes (eq. 2).
It receives the model, guide and baseline as arguments.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
import torch
from torch import nn

from rfe_pyro.data.state_range import StateRange
from rfe_pyro.data.tensors import TireData
from rfe_pyro.evaluation import metrics as M
from rfe_pyro.evaluation.references import References, compute_references, references_key
from rfe_pyro.fields import check_kinds
from rfe_pyro.inference.predict import force_pit, posterior_at_truth, predict
from rfe_pyro.physics.tir import TireParams
from rfe_pyro.references.oracle import oracle_prior_range

__all__ = ["EvalConfig", "Evaluation", "evaluate", "TAUS", "mu_metrics", "subset_rows",
           "scored_references"]

TAUS = (np.arange(99) + 0.5) / 99


@dataclass(frozen=True)
class EvalConfig:
    """``max_rows`` caps the rows scored per split (a seeded random subset; the oracle costs
    about 2.5 ms per row); ``oracle`` turns the reference posteriors off."""

    max_rows: int = 30000
    seed: int = 0
    oracle: bool = True
    grid_size: int = 201
    nodes: tuple[int, int, int] = (5, 5, 3)
    progress: bool = True

    def __post_init__(self) -> None:
        check_kinds(self)  # a value of another kind is named before it is compared
        if self.max_rows < 10:
            raise ValueError("max_rows must be >= 10")
        if self.grid_size < 21:
            raise ValueError("grid_size must be >= 21")


@dataclass
class Evaluation:
    """Metrics (nested dict, as in metrics.json) and the per-row tables behind them."""

    metrics: dict
    rows: dict[str, pd.DataFrame]  # per split: states, truth, estimates, scores
    references: References | None = None  # the test rows' references, when scored


def mu_metrics(y: np.ndarray, est: np.ndarray, nll: np.ndarray | None, pit: np.ndarray | None,
                quantiles: np.ndarray | None, train_mu: np.ndarray,
                groups: np.ndarray | None = None) -> dict:
    """The scores of one method's friction estimates on the rows; with ``groups`` (the rows'
    run ids) also the coverage's spread over the runs (``coverage_spread``, in points)."""
    out: dict = {"mae": M.mae(y, est), "rmse": M.rmse(y, est)}
    if nll is not None:
        out["msll"] = M.mean_nll(nll)
        if (spread := float(train_mu.std())) > 0:  # a trivial predictor of one value has none
            out["smsll"] = M.standardized_nll(nll, y, float(train_mu.mean()), spread)
    if pit is not None:
        cal = M.run_calibration(pit)
        out["coverage"] = {f"{round(lv * 100)}": c for lv, c in cal.coverage.items()}
        out["calibration_max_error"] = cal.max_abs_error
        out["calibration_curve"] = {"nominal": cal.nominal.tolist(),
                                    "empirical": cal.empirical.tolist()}
        if groups is not None and len(np.unique(groups)) > 1:
            sp = M.run_coverage_spread(pit, groups)
            out["coverage_spread"] = {
                "runs": sp.groups, "draws": sp.draws,
                **{f"{round(lv * 100)}": {"sd": 100 * sp.sd[lv],
                                          "interval": [100 * v for v in sp.interval[lv]]}
                   for lv in sp.sd}}
    if quantiles is not None:
        out["crps"] = float(M.crps_quantiles(y, quantiles, TAUS).mean())
    return out


def _runs(df: pd.DataFrame) -> np.ndarray | None:
    """The rows' run ids, the coverage spread's groups (None for a table without them)."""
    return df["run_id"].to_numpy() if "run_id" in df else None


def subset_rows(df: pd.DataFrame, n: int, seed: int) -> pd.DataFrame:
    if len(df) <= n:
        return df.reset_index(drop=True)
    return df.sample(n=n, random_state=seed).sort_index().reset_index(drop=True)


def _score_split(model: nn.Module, guide: nn.Module, baseline: nn.Module | None,
                 df: pd.DataFrame, observe: Sequence[str], train_mu: np.ndarray) -> tuple[dict,
                                                                                    pd.DataFrame]:
    data = TireData.from_frame(df, observe)
    # the forces' predictive at the true friction (Table II's force columns), with q's mean
    # and sd; q's own force predictive would need its quantiles and is not reported
    pred = predict(model, guide, data, mu=data.mu)
    s = posterior_at_truth(guide, data, TAUS)
    y = df["mu"].to_numpy(np.float64)
    res = {"rows": len(df), "mu": mu_metrics(y, pred.mu_loc, s["nll"], s["pit"],
                                              s["quantiles"], train_mu, _runs(df))}
    fp = force_pit(model, data.mu, data)
    table = df.copy()
    table["mu_loc"], table["mu_scale"] = pred.mu_loc, pred.mu_scale
    table["mu_nll"], table["mu_pit"] = s["nll"], s["pit"]
    for j, f in enumerate(observe):
        truth = df[f"{f}_true"] if f"{f}_true" in df else df[f]
        err = np.abs(pred.force_loc[:, j] - truth.to_numpy())
        cal = M.run_calibration(np.clip(fp[:, j], 0, 1))
        res[f] = {"coverage": {f"{round(lv * 100)}": c for lv, c in cal.coverage.items()},
                  "mae": float(err.mean()), "mean_sd": float(pred.force_scale[:, j].mean())}
        table[f"{f}_loc"] = pred.force_loc[:, j]
        table[f"{f}_scale"] = pred.force_scale[:, j]
    if baseline is not None:
        with torch.no_grad():
            det = baseline(data.inputs, data.obs).double().numpy()
        table["mu_det"] = det
        res["deterministic_mu"] = {"mae": M.mae(y, det), "rmse": M.rmse(y, det)}
    return res, table


def evaluate(model: nn.Module, guide: nn.Module, baseline: nn.Module | None,
             frames: Mapping[str, pd.DataFrame], observe: Sequence[str] = ("Fx", "Fy"),
             tire: TireParams | None = None, noise: Mapping | None = None,
             mu_mode: str = "discrete", config: EvalConfig = EvalConfig(),
             references: References | None = None) -> Evaluation:
    """Score ``frames`` (e.g. {"train": df, "test": df}); references on ``test`` when the
    true ``tire`` and ``noise`` model are given (simulated data): ``references`` where
    their key is the scored test rows' (an earlier evaluation's of the same rows and
    settings, :mod:`rfe_pyro.evaluation.references`), else computed here. The
    :class:`Evaluation` carries the references it used."""
    model.eval()
    guide.eval()
    train_mu = frames["train"]["mu"].to_numpy() if "train" in frames else frames["test"]["mu"]
    out: dict = {}
    rows: dict[str, pd.DataFrame] = {}
    for split, df in frames.items():
        sub = subset_rows(df, config.max_rows, config.seed)
        res, table = _score_split(model, guide, baseline, sub, observe, np.asarray(train_mu))
        det = res.pop("deterministic_mu", None)
        out[split] = res
        rows[split] = table
        if split == "test" and det is not None:
            out["deterministic"] = {"mu": det}
    refs = None
    if config.oracle and tire is not None and noise is not None and "test" in rows:
        refs = scored_references(rows["test"], observe, tire, noise, mu_mode, config, references)
        out.update(_reference_scores(rows["test"], refs, np.asarray(train_mu)))
    if "oracle" in out:
        o = out["oracle"]["mu"]
        gap = {"vi": {"msll": out["test"]["mu"]["msll"] - o["msll"],
                      "mae": out["test"]["mu"]["mae"] - o["mae"]},
               "grid": {"msll": out["grid"]["mu"]["msll"] - o["msll"],
                        "mae": out["grid"]["mu"]["mae"] - o["mae"]}}
        if "deterministic" in out:
            gap["deterministic"] = {"mae": out["deterministic"]["mu"]["mae"] - o["mae"]}
        out["gap_to_oracle"] = gap
    out["config"] = {"max_rows": config.max_rows, "seed": config.seed,
                     "grid_size": config.grid_size, "nodes": list(config.nodes),
                     "mu_mode": mu_mode,
                     "oracle_prior_range": list(oracle_prior_range(mu_mode)),
                     **({"references_key": refs.key} if refs is not None else {})}
    return Evaluation(out, rows, refs)


def scored_references(table: pd.DataFrame, observe: Sequence[str], tire: TireParams,
                      noise: Mapping, mu_mode: str, config: EvalConfig = EvalConfig(),
                      given: References | None = None) -> References:
    """The references :func:`evaluate` scores ``table`` (the test rows it picked) against,
    at ``config``'s settings: ``given`` where it holds these rows' (its key is theirs), else
    computed."""
    settings = dict(grid_size=config.grid_size, nodes=config.nodes, taus=TAUS)
    if given is not None and given.key == references_key(table, observe, tire, noise, mu_mode,
                                                         **settings):
        return given
    return compute_references(table, observe, tire, noise, mu_mode, progress=config.progress,
                              **settings)


def _reference_scores(table: pd.DataFrame, refs: References, train_mu: np.ndarray) -> dict:
    """The references' scores on the test rows, and their estimates in the rows' table."""
    y = table["mu"].to_numpy(np.float64)
    noisy, clean, disc = (refs.read_outs[k] for k in ("oracle", "oracle_clean", "grid"))
    table["oracle_mean"], table["oracle_sd"] = noisy["mean"], noisy["sd"]
    table["oracle_nll"], table["oracle_pit"] = noisy["nll"], noisy["pit"]
    table["grid_mean"] = disc["mean"]
    res = {}
    for name, post in (("oracle", noisy), ("oracle_clean", clean)):
        res[name] = {"mu": mu_metrics(y, post["mean"], post["nll"], post["pit"],
                                         post["quantiles"], train_mu, _runs(table))}
    res["grid"] = {"mu": mu_metrics(y, disc["mean"], disc["nll"], disc["pit"], None, train_mu),
                   "levels": refs.levels.tolist()}
    return res


def beyond_training(table: pd.DataFrame, states: StateRange) -> dict:
    """The scored rows beyond the run's training states (``rfe estimate``'s flag): how many,
    each way, and the amortized posterior's MAE and coverage of mu on them and on the rest
    (from the rows' PIT, the distribution's own cdf)."""
    ways = states.beyond(table["kappa"].to_numpy(), table["alpha"].to_numpy(),
                         table["Fz"].to_numpy())
    beyond = np.logical_or.reduce(list(ways.values()))
    y, loc, pit = (table[c].to_numpy(np.float64) for c in ("mu", "mu_loc", "mu_pit"))
    out: dict = {"rows": int(beyond.sum()), "share": float(beyond.mean()),
                 "ways": {w: int(m.sum()) for w, m in ways.items()},
                 "states": states.to_dict()}
    for name, rows in (("within", ~beyond), ("beyond", beyond)):
        if rows.any():
            out[name] = {"rows": int(rows.sum()), "mae": M.mae(y[rows], loc[rows]),
                         "coverage": {f"{round(lv * 100)}": M.coverage(pit[rows], lv)
                                      for lv in M.LEVELS}}
    return out

