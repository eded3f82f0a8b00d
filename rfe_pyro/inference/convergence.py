"""How a fit ends: the one early-stopping rule, the learning-rate schedule, the judgement of a
validation curve (converged, past its best, still improving) and the refusal of a fit that
diverged or did not learn (:class:`~rfe_pyro.inference.train_config.TrainingError`)."""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from rfe_pyro.inference.losses import VAL_NODES
from rfe_pyro.inference.train_config import TrainConfig, TrainingError

__all__ = ["FitResult", "EarlyStopping", "kept_val", "judge_curve", "convergence_report",
           "plateau_schedule", "check_learned", "diverged", "support_kept", "grad_norm",
           "DIVERGENCE_TOL"]

#: a fit whose best validation -ELBO is worse than the untrained model's by more than this
#: share (plus 1 nat) diverged. Early on, the labelled term can raise the unlabelled
#: validation -ELBO by a few nats before it falls (measured: +1.1 nats at step 300 of the
#: small dataset, seed 3), while a too-high learning rate gives 1e2-1e9 times the start.
DIVERGENCE_TOL = 0.25


@dataclass
class FitResult:
    """Loss history (per row, nats) and how training ended. ``steps_run`` is the number of
    SVI steps taken; ``val_loss0`` the validation loss before the first step."""

    steps: list[int] = field(default_factory=list)
    train_loss: list[float] = field(default_factory=list)
    val_steps: list[int] = field(default_factory=list)
    val_loss: list[float] = field(default_factory=list)
    val_loss0: float | None = None
    best_step: int = 0
    #: the validation loss of the parameters kept (at ``best_step``); the early stopping keeps
    #: only gains of at least its ``min_delta``, so ``min(val_loss)`` can be lower by less
    best_val: float | None = None
    steps_run: int = 0
    stopped_early: bool = False
    seconds: float = 0.0
    lr: list[float] = field(default_factory=list)  # learning rate after each validation
    convergence: dict = field(default_factory=dict)
    guide_fit: dict = field(default_factory=dict)  # the guide's refit, when guide_fit is one
    #: the prior's fit to the held-out runs' labels, when it has one (``prior.calibrate``)
    prior_calibration: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def kept_val(history: dict) -> float:
    """The validation value of the parameters a fit kept (``best_val``, at its best step),
    from a history dict of either phase; histories written before it was recorded give
    their curve's minimum, which the early stopping's ``min_delta`` keeps within 1e-4."""
    kept = history.get("best_val")
    return kept if kept is not None else min(history.get("val_loss") or [math.nan])


def grad_norm(opt) -> float:
    sq = [float(p.grad.detach().pow(2).sum()) for g in opt.param_groups for p in g["params"]
          if p.grad is not None]
    return math.sqrt(sum(sq))


def judge_curve(val_loss: list[float], val_steps: list[int], stopped_early: bool,
                best_step: int, tolerance: float) -> dict:
    """How a fit's deterministic validation curve ended: early stopped, past its best at the
    step limit (the best parameters are kept), flat (the slope over the last quarter of the
    checks below ``tolerance`` nats/row per 1000 steps) or still improving (not converged).
    """
    v, s = val_loss, val_steps
    k = max(2, len(v) // 4)
    slope = ((v[-1] - v[-k]) / (s[-1] - s[-k]) * 1000) if len(v) >= 2 else float("nan")
    flat = len(v) >= 2 and abs(slope) < tolerance
    past_best = len(v) >= 2 and slope > 0 and best_step < s[-1]
    if stopped_early:
        reason = "early stop: no improvement in the last checks"
    elif past_best:
        reason = (f"step limit reached; the validation loss rose after its best at step "
                  f"{best_step} (those parameters are kept)")
    else:
        reason = "step limit reached" + ("" if flat else ", still improving")
    return {"converged": bool(stopped_early or flat or past_best), "reason": reason,
            "val_slope_per_1000_steps": slope}


def convergence_report(res: FitResult, config: TrainConfig, grad_norm: float) -> dict:
    """How training ended, for history.json and the CLI (:func:`judge_curve`), with the final
    gradient norm and learning rate."""
    return {**judge_curve(res.val_loss, res.val_steps, res.stopped_early, res.best_step,
                          config.converged_slope),
            "final_grad_norm": grad_norm,
            "final_lr": res.lr[-1] if res.lr else config.lr,
            "validation": f"{config.validate_on} on held-out runs by {VAL_NODES} quantile "
            "nodes of q, deterministic"}


def diverged(step: int, what: str, value: float, lr: float) -> TrainingError:
    return TrainingError(
        f"training diverged: {what} is {value:.6g} at step {step}; the learning rate "
        f"({lr:g}) is likely too high, try --lr {lr / 10:g} (or check the data for outliers)")


@contextlib.contextmanager
def support_kept(step: Callable[[], int], lr: float):
    """A distribution's parameter outside its support once training has begun (torch's
    argument validation: a scale that underflowed to 0, a NaN location) is a divergence:
    raised as :class:`~rfe_pyro.inference.train_config.TrainingError` (exit 1, nothing written), not
    as a user's mistake. At step 1, before any update, it is a part's own error and passes
    through."""
    try:
        yield
    except ValueError as exc:
        if step() <= 1 or "to satisfy the constraint" not in str(exc):
            raise
        first = str(exc).splitlines()[0]
        raise TrainingError(
            f"training diverged: at step {step()} {first[:160]}; the learning rate ({lr:g}) "
            f"is likely too high, try --lr {lr / 10:g}") from exc


@dataclass
class EarlyStopping:
    """The one early-stopping rule (SVI and the L2 baseline): keep the best validation
    value's parameters; stop after ``patience`` checks without an improvement of at least
    ``min_delta``."""

    patience: int
    min_delta: float = 1e-4
    best: float = math.inf
    best_step: int = 0
    bad: int = 0
    best_state: object = None

    def update(self, value: float, step: int, snapshot: Callable[[], object]) -> bool:
        """Record one validation value; True when training should stop."""
        if value < self.best - self.min_delta:
            self.best, self.best_step, self.bad = value, step, 0
            self.best_state = snapshot()
            return False
        self.bad += 1
        return self.bad >= self.patience

    def state_dict(self) -> dict:
        return {"best": self.best, "best_step": self.best_step, "bad": self.bad,
                "best_state": self.best_state}

    def load_state_dict(self, d: dict) -> None:
        self.best, self.best_step, self.bad = d["best"], d["best_step"], d["bad"]
        self.best_state = d["best_state"]


def plateau_schedule(opt: torch.optim.Optimizer, config: TrainConfig,
                     ) -> torch.optim.lr_scheduler.ReduceLROnPlateau:
    """The learning-rate schedule of both phases, stepped once per validation check: the
    rate falls by ``lr_factor`` after ``lr_patience`` checks without a gain of 1e-4
    nats/row (the early stopping's ``min_delta``), so the last checks before early stopping
    refine instead of bouncing."""
    return torch.optim.lr_scheduler.ReduceLROnPlateau(
        opt, factor=config.lr_factor, patience=config.lr_patience,
        threshold=EarlyStopping.min_delta, threshold_mode="abs")


def check_learned(res: FitResult, stopper: EarlyStopping, config: TrainConfig,
                  runs: tuple[int, int] = (0, 0)) -> None:
    """Refuse a fit whose best held-out loss is worse than before training. ``runs``: the
    number of training and held-out runs, named in the message."""
    if res.val_loss0 is None or stopper.best_state is None or (
            stopper.best <= res.val_loss0 + DIVERGENCE_TOL * abs(res.val_loss0) + 1.0):
        return
    first, last = (res.train_loss[0], res.train_loss[-1]) if res.train_loss else (0.0, 0.0)
    if last < first - 1.0:
        # the training rows were learned (by more than a nat per row): not a divergence but
        # a model that does not carry over (measured: `rfe demo --mu continuous --seed 3`, 8
        # training runs, the MLP decoder 31.5 against 18.9 nats/row before training; the
        # hybrid decoder 13.2)
        raise TrainingError(
            f"the fit does not carry over to the held-out runs: the training rows' loss fell "
            f"from {first:.6g} to {last:.6g} nats/row, but the held-out runs' best validation "
            f"-ELBO ({stopper.best:.6g}) is worse than before training ({res.val_loss0:.6g}); "
            f"the {runs[1]} held-out run(s) are not predicted from the {runs[0]} training "
            "run(s): give more runs or maneuvers, or a decoder with the tire's physics "
            "(--decoder hybrid or mf, with the data's .tir)")
    raise TrainingError(
        f"training diverged: the best validation -ELBO ({stopper.best:.6g} nats/row) is "
        f"worse than before training ({res.val_loss0:.6g}); the learning rate (now "
        f"{config.lr:g}) is likely too high, or train longer")
