"""A learned prior's out-of-fold predictions: what p(mu | state) says about runs it never saw.

A StatePrior fitted on a few runs is right on them and over-confident on new ones; its
population weight ``w`` must be fitted to labels the prior did not learn from. The held-out
runs are such labels, but at small scale they are two runs, and ``w`` is as good as those two
are typical (the second tire over five datasets: w = 0.18 on one, where the test rows want
about 0.5). Cross-fitting uses every training run: the runs are dealt into folds, and each
fold's rows get the kernel of a prior fitted, afresh, on the other folds' labels, as the run's
own prior was fitted (the same steps and batch size; the run's first learning rate
throughout or, with the prior's ``fold_rates="schedule"``, step by step the rate the run's
schedule gave: :func:`run_learning_rates`). With folds of
maneuvers (one maneuver out at a time) the prior is asked what the test asks of it where the
test holds maneuvers out: about one it never saw.

:func:`calibrate_prior` is training's one call for it, after the tire model and before the
guide's refit: the held-out fit or the cross-fit, as the prior's ``population_fit`` says
(``auto``: :func:`population_fit_for` decides by the number of held-out runs).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

from rfe_pyro.data.tensors import TireData

__all__ = ["FOLDS", "FOLD_SEED", "cross_fitted_kernel", "calibrate_prior", "check_maneuvers",
           "population_fit_for", "run_learning_rates"]

#: folds of runs at most (leave-one-run-out below that many runs)
FOLDS = 10
#: offset of the folds' seeds from the training seed (apart from the refit restarts')
FOLD_SEED = 7_919


def run_learning_rates(lr: float, val_every: int, checked: Sequence[float], steps: int,
                       ) -> list[float]:
    """The learning rate of each of a run's first ``steps`` steps: ``lr`` until its first
    validation check, then what the schedule left after each check (``checked``, history's
    ``lr``: one entry per check, every ``val_every`` steps; the last one holds past its end).
    """
    if lr <= 0 or val_every < 1 or steps < 0:
        raise ValueError(f"run_learning_rates: lr must be > 0, val_every >= 1 and steps >= 0, "
                         f"got {lr}, {val_every}, {steps}")
    rates = [lr, *checked]
    return [rates[min((t - 1) // val_every, len(rates) - 1)] for t in range(1, steps + 1)]


def _fit_labels(prior: Any, inputs: Tensor, mu: Tensor, lrs: Sequence[float], batch_size: int,
                g: torch.Generator) -> None:
    """Maximum likelihood of the labels ``mu`` under p(mu | state) by Adam on minibatches,
    one step at each learning rate of ``lrs`` (the label term of the training objective, the
    only one the prior's net sees there when every row is labelled)."""
    opt = torch.optim.Adam(prior.net.parameters(), lr=lrs[0])
    for lr in lrs:
        for group in opt.param_groups:
            group["lr"] = lr
        i = torch.randint(0, len(mu), (min(batch_size, len(mu)),), generator=g)
        opt.zero_grad()
        (-prior.label_log_prob(inputs[i], mu[i]).mean()).backward()
        opt.step()


def cross_fitted_kernel(prior: Any, inputs: Tensor, mu: Tensor, groups: Tensor, *,
                        lrs: Sequence[float], batch_size: int, seed: int,
                        folds: int = FOLDS) -> tuple[tuple[Tensor, Tensor], dict]:
    """Each labelled row's (loc, scale) of p(mu | state) from a prior fitted without its
    group's fold (NaN on unlabelled rows), and what it did.

    ``prior`` has ``restarted(seed)``, ``label_log_prob`` and ``state_kernel`` (a
    :class:`models.priors.StatePrior`); ``mu`` the rows' labels (NaN: unlabelled);
    ``groups`` their run ids (or maneuver codes: any ids whose rows go out together). The
    groups with labels are dealt into ``min(folds, groups)`` folds under ``seed``; every
    fold's prior starts from ``prior.restarted`` under its own seed and takes one step at
    each learning rate of ``lrs``. The global random stream is left as it was."""
    if not lrs or batch_size < 1 or min(lrs) <= 0:
        raise ValueError(f"cross_fitted_kernel: lrs needs at least one step, each > 0, and "
                         f"batch_size must be >= 1, got {len(lrs)} steps (smallest "
                         f"{min(lrs, default=None)}) and {batch_size}")
    labelled = torch.isfinite(mu)
    ids = torch.unique(groups[labelled])
    if len(ids) < 2:
        raise ValueError("cross-fitting the prior needs labelled rows from at least two "
                         "groups (runs or maneuvers)")
    k = min(folds, len(ids))
    g = torch.Generator().manual_seed(seed + FOLD_SEED)
    fold_of = dict(zip(ids[torch.randperm(len(ids), generator=g)].tolist(),
                       [j % k for j in range(len(ids))], strict=True))
    fold = torch.tensor([fold_of.get(r, -1) for r in groups.tolist()])
    loc = torch.full_like(mu, float("nan"))
    scale = torch.full_like(mu, float("nan"))
    t0 = time.perf_counter()
    for j in range(k):
        held, rest = labelled & (fold == j), labelled & (fold != j)
        p = prior.restarted(seed + FOLD_SEED + 1 + j)
        with torch.enable_grad():
            _fit_labels(p, inputs[rest], mu[rest], lrs, batch_size, g)
        with torch.no_grad():
            loc[held], scale[held] = p.state_kernel(inputs[held])
    return (loc, scale), {"folds": k, "groups": len(ids), "steps": len(lrs),
                          "lr_range": [min(lrs), max(lrs)],
                          "seconds": time.perf_counter() - t0}


def check_maneuvers(prior: Any, data: TireData) -> None:
    """Refuse, before any training, a prior cross-fitted with folds of maneuvers on a table
    that does not name every row's maneuver."""
    if getattr(prior, "cross_fits", None) != "maneuvers":
        return
    if data.maneuver is None or bool((data.maneuver < 0).any()):
        what = ("has no maneuver column" if data.maneuver is None
                else f"names no maneuver on {int((data.maneuver < 0).sum()):,} rows")
        raise ValueError(f"population_fit=cross_fit_maneuvers leaves one maneuver out at a "
                         f"time, but the training table {what}: name each row's maneuver, "
                         "or use population_fit=cross_fit (folds of runs)")


def population_fit_for(prior: Any, val: TireData) -> tuple[str | None, dict]:
    """What a prior's population weight is fitted to on this split: the folds of its
    cross-fit ("runs" or "maneuvers") or None for the held-out runs, and, for
    ``population_fit=auto``, the rule's reading for history.json. "auto" cross-fits with
    folds of runs where fewer runs are held out than the cross-fit has folds (:data:`FOLDS`):
    there the held-out runs are too few to say how typical they are, while the cross-fit's
    folds see every run."""
    folds = getattr(prior, "cross_fits", None)
    if folds != "auto":
        return folds, {}
    runs = int(torch.unique(val.run_id).numel())
    folds = "runs" if runs < FOLDS else None
    return folds, {"rule": f"auto: {runs} held-out runs, "
                           f"{'fewer than' if folds else 'at least'} {FOLDS}"}


def calibrate_prior(prior: Any, val: TireData | None, labels: Tensor | None, data: TireData,
                    data_labels: Tensor, *, schedule: Sequence[float], batch_size: int,
                    seed: int) -> dict:
    """The prior's own fit to held-out labels (``prior.calibrate``), once the tire model is
    fitted and before the guide's refit; {} for a prior with none. By default the held-out
    runs' ``labels`` (their labelled rows' mu, NaN elsewhere); a prior that ``cross_fits``
    gets every run's labels (``data_labels`` on ``data``, then ``labels`` on ``val``) with
    each row's out-of-fold kernel (:func:`cross_fitted_kernel`, each fold fitted for as many
    steps as ``schedule`` has, the tire model's learning rate at each of its steps up to its
    best (:func:`run_learning_rates`): at its first rate, or at each step's with the prior's
    ``fold_rates="schedule"``; at the run's ``batch_size``, its folds dealt under
    ``seed``)."""
    if not getattr(prior, "calibrates", False):
        return {}
    if val is None or labels is None:
        raise ValueError(f"the {type(prior).__name__} (population_mix) needs held-out "
                         "runs (val_fraction > 0)")
    folds, rule = population_fit_for(prior, val)
    if not folds:
        return {**prior.calibrate(val.inputs, labels), **rule}
    inputs = torch.cat([data.inputs, val.inputs])
    mu = torch.cat([data_labels, labels])
    if folds == "maneuvers":  # leave one maneuver out: as many folds as maneuvers
        check_maneuvers(prior, data)
        check_maneuvers(prior, val)
        groups = torch.cat([data.maneuver, val.maneuver])
        most = int(torch.unique(groups).numel())
    else:
        groups, most = torch.cat([data.run_id, val.run_id]), FOLDS
    if not schedule:
        raise ValueError("calibrate_prior: the schedule needs the learning rate of at least "
                         "one step (the tire model's steps up to its best)")
    rates = getattr(prior, "fold_rates", "first")
    lrs = list(schedule) if rates == "schedule" else [schedule[0]] * len(schedule)
    kernel, done = cross_fitted_kernel(prior, inputs, mu, groups, lrs=lrs,
                                       batch_size=batch_size, seed=seed, folds=most)
    return {**prior.calibrate(inputs, mu, kernel), **done, "grouped_by": folds,
            "fold_rates": rates, **rule}
