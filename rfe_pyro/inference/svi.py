"""Joint training of a tire model and a friction guide by SVI (paper eqs. 4-6): :func:`fit`.

The ELBO is Pyro's (``Trace_ELBO``, or ``TraceMeanField_ELBO`` with the KL term analytic as in
the paper) or a per-row multi-particle objective (:mod:`rfe_pyro.inference.objectives`),
maximized with Adam on minibatches. Model and guide are ``PyroModule``s whose
networks are plain ``torch.nn`` modules, so the optimizer is ``torch.optim.Adam`` over their
parameters and the loss is ``elbo.differentiable_loss``: this is SVI without Pyro's global
param store, so several fitted models coexist and a saved run reloads exactly.

Its parts, one job a module: the settings (:mod:`~rfe_pyro.inference.train_config`), what a
step draws (:mod:`~rfe_pyro.inference.batches`), the losses (:mod:`~rfe_pyro.inference.losses`),
how a fit ends (:mod:`~rfe_pyro.inference.convergence`), its checkpoint
(:mod:`~rfe_pyro.inference.checkpoint`) and the cut fit's refit of the guide
(:mod:`~rfe_pyro.inference.refit`).
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import pyro
import torch
from torch import Tensor, nn
from tqdm.auto import tqdm

from rfe_pyro.data.tensors import TireData, held_out_runs
from rfe_pyro.inference.batches import Minibatches, joint_parameters, label_rows
from rfe_pyro.inference.checkpoint import FitState, restore_checkpoint, save_checkpoint
from rfe_pyro.inference.convergence import (
    EarlyStopping,
    FitResult,
    check_learned,
    convergence_report,
    diverged,
    grad_norm,
    plateau_schedule,
    support_kept,
)
from rfe_pyro.inference.losses import (
    cut_step,
    cut_validation_loss,
    labelled_validation_loss,
    make_elbo,
    svi_loss,
    validation_loss,
)
from rfe_pyro.inference.prior_fit import calibrate_prior, check_maneuvers, run_learning_rates
from rfe_pyro.inference.refit import fit_guide, refit_starts
from rfe_pyro.inference.train_config import GUIDE_REFITS, TrainConfig, TrainingError

# TrainConfig, FitResult and TrainingError are fit's own signature and result: importable
# from here, their homes being train_config and convergence
__all__ = ["TrainConfig", "FitResult", "TrainingError", "fit", "recalibrate_prior",
           "training_split", "split_and_label", "check_labels", "check_prior_calibration"]


def _check_val(st: FitState, v: float, step: int, config: TrainConfig, model, guide) -> bool:
    """Record a validation loss; True when early stopping says stop."""
    if not math.isfinite(v):
        raise diverged(step, "the validation -ELBO", v, config.lr)
    st.res.val_steps.append(step)
    st.res.val_loss.append(v)
    stop = st.stopper.update(v, step, lambda: (copy.deepcopy(model.state_dict()),
                                               copy.deepcopy(guide.state_dict())))
    st.res.best_step = st.stopper.best_step
    return stop


def check_labels(data: TireData, config: TrainConfig, held_out: bool = True) -> None:
    """Refuse, before any work, a table whose labels ``config`` cannot train on: none with
    ``labelled_fraction > 0``, or (``held_out``: validation runs drawn from ``data``) too few
    runs with labels to hold one out (:func:`~rfe_pyro.data.tensors.held_out_runs`)."""
    labelled = config.labelled_fraction > 0
    if labelled and not torch.isfinite(data.mu).any():
        raise ValueError("no training row has its friction mu (labelled_fraction > 0 needs "
                         "ground truth on part of the rows: the labelled rows give the latent "
                         "its meaning; a row without mu is an unlabelled row)")
    if held_out and config.val_fraction > 0:
        held_out_runs(data.run_id, config.val_fraction, config.seed,
                      data.mu if labelled else None)


def split_and_label(data: TireData, val: TireData | None, config: TrainConfig,
                    ) -> tuple[TireData, TireData | None, Tensor]:
    """Hold out validation runs (at most ``val_rows`` rows) and label a fraction of the rest."""
    check_labels(data, config, held_out=val is None)
    if val is None and config.val_fraction > 0:
        # validation scores the fit against the friction: runs with labels are held out
        data, val = data.split_runs(config.val_fraction, seed=config.seed,
                                    labelled=config.labelled_fraction > 0)
    if val is not None and len(val) > config.val_rows:
        g = torch.Generator().manual_seed(config.seed + 1)
        val = val.subset(torch.randperm(len(val), generator=g)[: config.val_rows])
    return data, val, label_rows(data.mu, config.labelled_fraction, config.seed)


def _runs(d: TireData) -> int:
    return int(torch.unique(d.run_id).numel())


def _calibrates(model: nn.Module) -> bool:
    """Whether the model's prior is fitted to held-out runs after the tire model (the
    optional ``calibrates`` / ``calibrate`` contract of a prior)."""
    return bool(getattr(model.prior, "calibrates", False))


def check_prior_calibration(model: nn.Module, config: TrainConfig) -> None:
    """Refuse, before any training, a prior fitted to the held-out runs (e.g. a StatePrior
    with ``population_mix``) without them or without a guide refitted to it afterwards."""
    if not _calibrates(model):
        return
    name = type(model.prior).__name__
    if config.guide_fit not in GUIDE_REFITS:
        raise ValueError(f"the {name} (population_mix) is fitted to the held-out runs after "
                         "the tire model, so the guide must be refitted to it: add --cut "
                         "--guide-fit simulated (or exact)")
    if config.val_fraction == 0:
        raise ValueError(f"the {name} (population_mix) is fitted to the held-out runs' "
                         "labels: it needs val_fraction > 0")


def recalibrate_prior(model: nn.Module, data: TireData, config: TrainConfig, steps: int,
                      population_fit: str | None = None,
                      checked_lrs: Sequence[float] = (), fold_rates: str | None = None,
                      ) -> dict:
    """Fit a trained model's prior to held-out labels again, as :func:`fit` did with this
    ``config`` on the training table ``data`` (the same held-out runs, the same labels),
    with ``population_fit`` in place of the prior's own when given (one of
    :data:`models.priors.POPULATION_FITS`; ``steps``: each cross-fit fold's, the tire
    model's best step in training; ``checked_lrs``: its learning rate after each validation
    check, history's ``lr``, which folds with ``fold_rates="schedule"`` replay; none:
    ``config.lr`` throughout), and ``fold_rates`` in place of the prior's own when given.
    The prior keeps the new weight; the guide is not refitted. What a benchmark uses to
    weigh one population fit against the other on a run."""
    if not _calibrates(model):
        raise ValueError(f"the {type(model.prior).__name__} has no fit to held-out labels")
    data, val, mu_label, labels = training_split(data, config)
    own = model.prior.population_fit, model.prior.fold_rates
    model.prior.population_fit = population_fit or own[0]
    model.prior.fold_rates = fold_rates or own[1]
    try:
        return calibrate_prior(
            model.prior, val, labels, data, mu_label,
            schedule=run_learning_rates(config.lr, config.val_every, checked_lrs, steps),
            batch_size=config.batch_size, seed=config.seed)
    finally:
        model.prior.population_fit, model.prior.fold_rates = own


def training_split(data: TireData, config: TrainConfig,
                   ) -> tuple[TireData, TireData | None, Tensor, Tensor | None]:
    """The training rows, the held-out runs, and their labels (mu on labelled rows, NaN
    elsewhere) as :func:`fit` makes them from the table ``data`` with this ``config``: what a
    benchmark needs to redo a step of a trained run on the same rows."""
    data, val, mu_label = split_and_label(data, None, config)
    labels = None if val is None else label_rows(val.mu, config.labelled_fraction,
                                                 config.seed + 2)
    return data, val, mu_label, labels


def fit(model: nn.Module, guide: nn.Module, data: TireData, config: TrainConfig = TrainConfig(),
        val: TireData | None = None, *, checkpoint: str | Path | None = None,
        resume: dict | None = None,
        on_step: Callable[[int, float], None] | None = None, workers: int = 1) -> FitResult:
    """Train ``model`` and ``guide`` jointly on ``data`` (which must carry ground-truth mu for
    the labelled fraction). Without ``val``, ``config.val_fraction`` of the runs is held out.
    Restores the parameters of the best validation ELBO; returns the history.

    ``checkpoint``: a file to save the whole state to every ``config.checkpoint_every``
    steps (atomically); ``resume``: such a checkpoint, loaded, to continue from (the result
    equals an uninterrupted fit with the same seed). ``on_step(step, loss)`` is called after
    every step. ``workers``: processes for the guide's refit starts side by side
    (:func:`~rfe_pyro.inference.refit.fit_guide`; the same bytes with any number). Raises
    :class:`~rfe_pyro.inference.train_config.TrainingError` when the loss becomes non-finite or the
    best validation loss is no better than before training.
    """
    check_prior_calibration(model, config)
    check_maneuvers(model.prior, data)
    torch.manual_seed(config.seed)
    pyro.set_rng_seed(config.seed)
    data, val, mu_label = split_and_label(data, val, config)
    # validation: the training objective on held-out runs, labelled in the same proportion
    # (the cut's objective needs the labels: it always validates the objective)
    val_kw = {} if val is None or (config.validate_on == "unlabelled" and not config.cut) else {
        "mu_label": label_rows(val.mu, config.labelled_fraction, config.seed + 2),
        "supervised_weight": config.supervised_weight}
    val_fn = (labelled_validation_loss if config.validate_on == "labelled"
              else cut_validation_loss if config.cut else validation_loss)
    hidden = torch.full_like(mu_label, float("nan"))  # the cut's guide term: labels hidden
    elbo = make_elbo(config.elbo, config.num_particles)
    opt = torch.optim.Adam(joint_parameters(model, guide), lr=config.lr)
    sched = plateau_schedule(opt, config)
    batches = Minibatches(len(data), config.batch_size, config.seed)
    t0 = time.perf_counter()
    stopper = EarlyStopping(config.patience)
    if resume is not None:
        st = restore_checkpoint(resume, model, guide, opt, batches, stopper)
        sched.load_state_dict(resume["sched"])
        built = resume.get("guide_built")
        if config.guide_start != "trained" and built is None:
            raise ValueError("this checkpoint does not hold the guide as built, which "
                             f"guide_start {config.guide_start!r} refits from: train again "
                             "without resuming")
    else:
        # the refit's start, when it is the guide as given (the first phase moves it)
        built = copy.deepcopy(guide.state_dict()) if config.guide_start != "trained" else None
        st = FitState(stopper)
        if val is not None:
            st.res.val_loss0 = val_fn(model, guide, val, **val_kw)
    res = st.res
    seconds0 = res.seconds
    bar = tqdm(range(st.step + 1, config.steps + 1), desc="SVI", disable=not config.progress,
               mininterval=0.5, initial=st.step, total=config.steps)
    stop = False
    with support_kept(lambda: step, config.lr):
        for step in bar:
            opt.zero_grad()
            if config.cut:
                value = cut_step(elbo, model, guide, data, mu_label, hidden, next(batches),
                                  config.supervised_weight, config.warm_start).item()
            else:
                loss = svi_loss(elbo, model, guide, data, mu_label, next(batches),
                                 config.supervised_weight)
                value = loss.item()
                if math.isfinite(value):
                    loss.backward()
            if not math.isfinite(value):
                raise diverged(step, "the training loss", value, config.lr)
            opt.step()
            st.step = res.steps_run = step
            st.running = value if st.running is None else 0.98 * st.running + 0.02 * value
            if step % 50 == 0 or step == 1:
                res.steps.append(step)
                res.train_loss.append(st.running)
                bar.set_postfix(loss=f"{st.running:.3f}")
            if val is not None and (step % config.val_every == 0 or step == config.steps):
                stop = _check_val(st, val_fn(model, guide, val, **val_kw), step, config,
                                  model, guide)
                sched.step(res.val_loss[-1])
                res.lr.append(opt.param_groups[0]["lr"])
                bar.set_postfix(loss=f"{st.running:.3f}", val=f"{res.val_loss[-1]:.3f}")
            if checkpoint is not None and step % config.checkpoint_every == 0 and not stop:
                res.seconds = seconds0 + time.perf_counter() - t0
                save_checkpoint(Path(checkpoint), st, model, guide, opt, batches,
                                 {"seed": config.seed}, sched, built)
            if on_step is not None:
                on_step(step, value)
            if stop:
                res.stopped_early = True
                break
    bar.close()
    check_learned(res, stopper, config, (_runs(data), _runs(val) if val is not None else 0))
    best = stopper.best_state
    if best is not None:
        model.load_state_dict(best[0])
        guide.load_state_dict(best[1])
        res.best_val = stopper.best
    else:
        res.best_step = res.steps_run
    # the gradients of the last step are still in .grad (zeroed only before a backward)
    res.convergence = convergence_report(res, config, grad_norm(opt))
    if config.guide_fit in GUIDE_REFITS:
        res.prior_calibration = calibrate_prior(
            model.prior, val, val_kw.get("mu_label"), data, mu_label,
            schedule=run_learning_rates(config.lr, config.val_every, res.lr,
                                        max(res.best_step, 1)),
            batch_size=config.batch_size, seed=config.seed)
        res.guide_fit = fit_guide(model, guide, data, val, config, refit_starts(
            config.guide_start, guide.state_dict(), built), workers)
    res.seconds = seconds0 + time.perf_counter() - t0
    return res
