"""A learned prior's out-of-fold predictions: what p(mu | state) says about runs it never saw.

A StatePrior fitted on a few runs is right on them and over-confident on new ones; its
population weight ``w`` must be fitted to labels the prior did not learn from. The held-out
runs are such labels, but at small scale they are two runs, and ``w`` is as good as those two
are typical (the second tire over five datasets: w = 0.18 on one, where the test rows want
about 0.5). Cross-fitting uses every training run: the runs are dealt into folds, and each
fold's rows get the kernel of a prior fitted, afresh, on the other folds' labels, as the run's
own prior was fitted (the same steps, batch size and learning rate). With folds of
maneuvers (one maneuver out at a time) the prior is asked what the test asks of it where the
test holds maneuvers out: about one it never saw.
"""

from __future__ import annotations

import time
from typing import Any

import torch
from torch import Tensor

__all__ = ["FOLDS", "FOLD_SEED", "cross_fitted_kernel"]

#: folds of runs at most (leave-one-run-out below that many runs)
FOLDS = 10
#: offset of the folds' seeds from the training seed (apart from the refit restarts')
FOLD_SEED = 7_919


def _fit_labels(prior: Any, inputs: Tensor, mu: Tensor, steps: int, batch_size: int,
                lr: float, g: torch.Generator) -> None:
    """Maximum likelihood of the labels ``mu`` under p(mu | state) by Adam on minibatches
    (the label term of the training objective, the only one the prior's net sees there when
    every row is labelled)."""
    opt = torch.optim.Adam(prior.net.parameters(), lr=lr)
    for _ in range(steps):
        i = torch.randint(0, len(mu), (min(batch_size, len(mu)),), generator=g)
        opt.zero_grad()
        (-prior.label_log_prob(inputs[i], mu[i]).mean()).backward()
        opt.step()


def cross_fitted_kernel(prior: Any, inputs: Tensor, mu: Tensor, groups: Tensor, *,
                        steps: int, batch_size: int, lr: float, seed: int,
                        folds: int = FOLDS) -> tuple[tuple[Tensor, Tensor], dict]:
    """Each labelled row's (loc, scale) of p(mu | state) from a prior fitted without its
    group's fold (NaN on unlabelled rows), and what it did.

    ``prior`` has ``restarted(seed)``, ``label_log_prob`` and ``state_kernel`` (a
    :class:`models.priors.StatePrior`); ``mu`` the rows' labels (NaN: unlabelled);
    ``groups`` their run ids (or maneuver codes: any ids whose rows go out together). The
    groups with labels are dealt into ``min(folds, groups)`` folds under ``seed``; every
    fold's prior starts from ``prior.restarted`` under its own seed. The global random
    stream is left as it was."""
    if steps < 1 or batch_size < 1 or lr <= 0:
        raise ValueError(f"cross_fitted_kernel: steps and batch_size must be >= 1 and lr > 0, "
                         f"got {steps}, {batch_size}, {lr}")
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
            _fit_labels(p, inputs[rest], mu[rest], steps, batch_size, lr, g)
        with torch.no_grad():
            loc[held], scale[held] = p.state_kernel(inputs[held])
    return (loc, scale), {"folds": k, "groups": len(ids), "steps": steps,
                          "seconds": time.perf_counter() - t0}
