"""Joint training of a tire model and a friction guide by SVI (paper eqs. 4-6).

The ELBO is Pyro's (``Trace_ELBO``, or ``TraceMeanField_ELBO`` with the KL term analytic as in
the paper) or a per-row multi-particle objective (:mod:`rfe_pyro.inference.objectives`),
maximized with Adam on minibatches. Model and guide are ``PyroModule``s whose
networks are plain ``torch.nn`` modules, so the optimizer is ``torch.optim.Adam`` over their
parameters and the loss is ``elbo.differentiable_loss``: this is SVI without Pyro's global
param store, so several fitted models coexist and a saved run reloads exactly.
"""

from __future__ import annotations

import contextlib
import copy
import math
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import pyro
import torch
from pyro.infer import Trace_ELBO, TraceMeanField_ELBO
from torch import Tensor, nn
from tqdm.auto import tqdm

from rfe_pyro.data.tensors import TireData
from rfe_pyro.inference.envelope_check import AdaptiveEnvelope, run_envelope_check
from rfe_pyro.inference.objectives import (
    ExactPosteriorFit,
    PerRowIWAE,
    PerRowRWS,
    SimulatedPosteriorFit,
    StateEnvelope,
)
from rfe_pyro.inference.prior_fit import calibrate_prior, check_maneuvers, run_learning_rates
from rfe_pyro.nets import reinitialized
from rfe_pyro.processes import module_bytes, module_from_bytes, spawn_pool, spawnable

__all__ = ["TrainConfig", "FitResult", "TrainingError", "EarlyStopping", "fit", "fit_guide",
           "make_elbo", "frozen", "recalibrate_prior", "training_split",
           "label_rows", "Minibatches", "joint_parameters", "load_checkpoint"]


#: a fit whose best validation -ELBO is worse than the untrained model's by more than this
#: share (plus 1 nat) diverged. Early on, the labelled term can raise the unlabelled
#: validation -ELBO by a few nats before it falls (measured: +1.1 nats at step 300 of the
#: small dataset, seed 3), while a too-high learning rate gives 1e2-1e9 times the start.
DIVERGENCE_TOL = 0.25


#: the training objectives by name (see :func:`make_elbo`)
ELBOS = ("meanfield", "trace", "iwae", "rws")


#: what early stopping watches on the held-out runs: the training objective, the unlabelled
#: -ELBO, or (cut with an exact refit) the labelled rows' objective, which is all the tire
#: model learns from under the cut; the guide's ELBO there would stop the model too early
#: (measured: a fully labelled cut fit's best step 2,250 of 20,000, its model's exact
#: posterior log loss -0.61 against -0.80 for the same model fitted to the end)
VALIDATE_ON = ("objective", "unlabelled", "labelled")
#: the seed offset of the guide refit's k-th start (``config.seed + RESTART_SEED * k``):
#: far from the other streams drawn from ``config.seed`` (+1, +2, +3)
RESTART_SEED = 1000
#: the cut fit's refits of the guide to its frozen model's posterior (see :func:`fit_guide`)
GUIDE_REFITS = ("exact", "simulated")
GUIDE_STATES = ("rows", "recombined", "mirrored", "envelope", "adaptive")
#: how often (steps) the "adaptive" refit redraws its pool of envelope states, and the seed
#: its pools are drawn under (plus the step)
ADAPTIVE_EVERY = 250
ADAPTIVE_SEED = 1000
#: where the guide's refit starts (see ``TrainConfig.guide_start``); "both" refits from each
GUIDE_STARTS = ("trained", "built", "both")


class TrainingError(RuntimeError):
    """Training that diverged or did not learn: never saved as a result."""


@dataclass(frozen=True)
class TrainConfig:
    """SVI settings. ``steps`` is a maximum: early stopping on the deterministic validation
    loss of held-out runs (``validate_on``) ends sooner once it has not improved for
    ``patience`` checks."""

    steps: int = 20000
    batch_size: int = 1024
    lr: float = 1e-3
    elbo: str = "meanfield"
    num_particles: int = 1
    labelled_fraction: float = 0.5
    val_fraction: float = 0.15
    val_every: int = 250
    val_rows: int = 20000
    patience: int = 8
    seed: int = 0
    progress: bool = True
    #: weight of Kingma et al.'s (2014) labelled term: -weight * mean log q(mu_GT | F, state)
    #: on labelled rows, which trains the encoder directly where labels exist (0: off)
    supervised_weight: float = 1.0
    #: steps between checkpoints (when fit is given a checkpoint path); resume restarts there
    checkpoint_every: int = 1000
    #: early stopping watches "objective" (the training objective on held-out runs, labelled
    #: in the same proportion) or "unlabelled" (their unlabelled -ELBO only)
    validate_on: str = "objective"
    #: learning-rate schedule: multiply by lr_factor after lr_patience checks without gain
    lr_factor: float = 0.3
    lr_patience: int = 3
    #: a run at its step limit counts as converged when its validation loss changes by less
    #: than this many nats/row per 1000 steps
    converged_slope: float = 0.002
    #: cut feedback (modular inference; Plummer 2015): the tire model learns from the
    #: labelled rows only, and the guide from every row's unlabelled ELBO under that model
    #: (its gradient does not reach the model). Without the cut, unlabelled rows let the
    #: latent absorb what the decoder misfits, and it stops meaning friction
    cut: bool = False
    #: the guide of a cut fit: "elbo" (trained by every row's unlabelled ELBO), "exact"
    #: (then, the model frozen, refitted to the model's exact 1-D posterior of every
    #: training row by the mass-covering KL on a grid,
    #: :class:`~rfe_pyro.inference.objectives.ExactPosteriorFit`) or "simulated" (refitted
    #: on fresh draws from the frozen model at the training rows' states,
    #: :class:`~rfe_pyro.inference.objectives.SimulatedPosteriorFit`); see :func:`fit_guide`
    guide_fit: str = "elbo"
    #: the states a "simulated" refit draws at: "rows" (the training rows'), "recombined"
    #: (half of each batch at states recombined from the columns' marginals) or "mirrored"
    #: (recombined, the slips with random signs), see
    #: :meth:`~rfe_pyro.inference.objectives.SimulatedPosteriorFit.recombined`, or
    #: "envelope" (half drawn evenly over the rows' envelope,
    #: :class:`~rfe_pyro.inference.objectives.StateEnvelope`) or "adaptive" (half drawn over
    #: the envelope where the guide's per-draw KL was largest, redrawn every
    #: ``ADAPTIVE_EVERY`` steps, :class:`~rfe_pyro.inference.envelope_check.AdaptiveEnvelope`)
    guide_states: str = "rows"
    #: the step limit of the guide's refit (``guide_fit`` "exact" or "simulated"; a fit
    #: without a refit has no use for it); None: ``steps``. The tire model's fit and the
    #: refit need different budgets: at the small scale the model's held-out objective is
    #: flat after 1,500-2,250 steps and the refit still improves at 4,000
    guide_steps: int | None = None
    #: under the cut with a refit, whether the first phase also trains the guide by every
    #: row's unlabelled ELBO, a warm start for the refit. False: the guide learns only
    #: through the labelled rows' objective until its refit, and a first-phase step takes
    #: about 30 % less time (that ELBO runs the decoder once more per step; measured 57 -> 40
    #: ms at the small scale); needs validate_on "labelled" (so a refit), which judges the
    #: tire model only
    warm_start: bool = True
    #: a "simulated" refit's weight on the mode-seeking KL(q || p) beside its mass-covering
    #: KL (:meth:`~rfe_pyro.inference.objectives.SimulatedPosteriorFit.loss`); 0: off. The
    #: exact posterior's edge where the force needs a friction at least so high is steep,
    #: and a mixture fitted by the mass-covering KL alone leaves mass below it
    reverse_kl: float = 0.0
    #: where the guide's refit starts: "trained" (the guide as the tire model's fit left it)
    #: or "built" (as :func:`fit` received it, the first phase undone). Without the warm
    #: start the first phase still moves the guide, through the labelled rows' ELBO (their q
    #: folded with the informative prior, :class:`~guides.amortized.LabelUpdate`), and away
    #: from the unlabelled rows' posterior: measured on the discrete seed-1 study run, the
    #: refit's held-out objective at its start 134 nats/row against 45 for the guide as built.
    #: "both" refits from each and keeps the one with the lower held-out objective: which
    #: start ends better differs with the scale (at paper scale the guide as built on two
    #: runs of four, at the small scale the guide as trained on four of four)
    guide_start: str = "trained"
    #: starts of the guide's refit (``guide_fit`` "exact" or "simulated"): the first from the
    #: guide as it is, each other from the same guide with its linear layers re-initialized
    #: under ``seed`` and the start's number; the start with the lowest validation objective
    #: is kept. The refit lands in optima whose KL to the exact posterior differs by up to a
    #: factor of two between starts, and that objective ordered 13 of 17 pairs of starts as
    #: the KL did (benchmarks/guide_states.py --init-seed, docs/results.md); each start costs
    #: one refit
    guide_restarts: int = 1

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 1 or self.num_particles < 1:
            raise ValueError("steps, batch_size and num_particles must be >= 1")
        if not self.lr > 0:
            raise ValueError("lr must be > 0")
        if self.elbo not in ELBOS:
            raise ValueError(f"elbo must be one of {', '.join(ELBOS)}, got {self.elbo!r}")
        if self.elbo == "rws" and self.num_particles < 2:
            raise ValueError("elbo 'rws' needs num_particles >= 2 (e.g. 8)")
        if self.validate_on not in VALIDATE_ON:
            raise ValueError(f"validate_on must be one of {', '.join(VALIDATE_ON)}")
        if self.validate_on == "labelled" and self.guide_fit not in GUIDE_REFITS:
            raise ValueError("validate_on 'labelled' judges the tire model only: it needs cut "
                             "and guide_fit 'exact' or 'simulated' (the guide is refitted "
                             "afterwards)")
        if not 0 < self.lr_factor <= 1 or self.lr_patience < 1:
            raise ValueError("lr_factor must be in (0, 1] and lr_patience >= 1")
        if not 0.0 <= self.labelled_fraction <= 1.0:
            raise ValueError("labelled_fraction must be in [0, 1]")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError("val_fraction must be in [0, 1)")
        if self.supervised_weight < 0:
            raise ValueError("supervised_weight must be >= 0")
        if self.guide_fit not in ("elbo", *GUIDE_REFITS):
            raise ValueError("guide_fit must be 'elbo', 'exact' or 'simulated', got "
                             f"{self.guide_fit!r}")
        if self.guide_fit in GUIDE_REFITS and not self.cut:
            raise ValueError(f"guide_fit {self.guide_fit!r} needs cut: fitted to its model's "
                             "posterior, the guide's term must not train the model")
        if self.guide_states not in GUIDE_STATES:
            raise ValueError(f"guide_states must be one of {', '.join(GUIDE_STATES)}, got "
                             f"{self.guide_states!r}")
        if self.guide_states != "rows" and self.guide_fit != "simulated":
            raise ValueError(f"guide_states {self.guide_states!r} needs guide_fit 'simulated' "
                             "(only a refit on draws from the model chooses its states)")
        if not self.warm_start and self.validate_on != "labelled":
            raise ValueError("warm_start False leaves the guide to the labelled rows' "
                             "objective until its refit: "
                             "it needs validate_on 'labelled' (and so cut and guide_fit "
                             "'exact' or 'simulated')")
        if not (math.isfinite(self.reverse_kl) and self.reverse_kl >= 0):
            raise ValueError(f"reverse_kl must be a finite weight >= 0, got {self.reverse_kl}")
        if self.reverse_kl > 0 and self.guide_fit != "simulated":
            raise ValueError("reverse_kl weighs a term of the simulated refit: it needs "
                             "guide_fit 'simulated'")
        if self.guide_start not in GUIDE_STARTS:
            raise ValueError(f"guide_start must be one of {', '.join(GUIDE_STARTS)}, got "
                             f"{self.guide_start!r}")
        if self.guide_start == "built" and self.warm_start:
            raise ValueError("guide_start 'built' undoes the first phase's training of the "
                             "guide: it needs warm_start False (the warm start would be lost)")
        if self.guide_start == "both" and (self.guide_fit not in GUIDE_REFITS
                                           or self.val_fraction == 0):
            raise ValueError("guide_start 'both' chooses between two refits of the guide by "
                             "their held-out objective: it needs guide_fit 'exact' or "
                             "'simulated' and val_fraction > 0")
        if self.guide_restarts < 1:
            raise ValueError(f"guide_restarts must be >= 1, got {self.guide_restarts}")
        if self.guide_restarts > 1 and (self.guide_fit not in GUIDE_REFITS
                                        or self.val_fraction == 0):
            raise ValueError("guide_restarts > 1 chooses among refits of the guide by their "
                             "held-out objective: it needs guide_fit 'exact' or 'simulated' "
                             "and val_fraction > 0")
        if self.guide_steps is not None and self.guide_steps < 1:
            raise ValueError("guide_steps must be >= 1 (or None: steps)")
        if self.cut and self.labelled_fraction == 0:
            raise ValueError("cut needs labelled rows (labelled_fraction > 0): with the cut "
                             "the tire model learns from them only")
        if min(self.val_every, self.patience, self.val_rows, self.checkpoint_every) < 1:
            raise ValueError("val_every, val_rows, patience and checkpoint_every must be >= 1")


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


def make_elbo(name: str, num_particles: int = 1):
    """The objective by name: 'trace' (Pyro's Trace_ELBO), 'meanfield' (TraceMeanField_ELBO,
    analytic KL), 'iwae' (the importance-weighted bound per row, :class:`PerRowIWAE`; it
    needs num_particles > 1 to differ from the ELBO) or 'rws' (reweighted wake-sleep with
    per-row weights, :class:`PerRowRWS`: the guide trained on the mass-covering KL; needs
    num_particles > 1). Each has ``differentiable_loss(model, guide, inputs, obs, ...)``."""
    if name == "rws":
        return PerRowRWS(num_particles)
    if name == "iwae":
        return PerRowIWAE(num_particles)
    cls = {"trace": Trace_ELBO, "meanfield": TraceMeanField_ELBO}[name]
    return cls(num_particles=num_particles, vectorize_particles=num_particles > 1,
               max_plate_nesting=1)


def label_rows(mu: Tensor, fraction: float, seed: int) -> Tensor:
    """Ground truth on a random ``fraction`` of the rows, NaN on the others."""
    g = torch.Generator().manual_seed(seed)
    keep = torch.rand(mu.shape, generator=g) < fraction
    return torch.where(keep, mu, torch.full_like(mu, float("nan")))


class Minibatches:
    """Endless shuffled index batches (epochs without replacement) whose position can be
    saved and restored, so a resumed fit draws the batches an uninterrupted one would."""

    def __init__(self, n: int, batch_size: int, seed: int) -> None:
        self.n, self.batch_size = n, min(batch_size, n)
        self.generator = torch.Generator().manual_seed(seed)
        self.perm: Tensor | None = None
        self.pos = 0

    def __iter__(self) -> Iterator[Tensor]:
        return self

    def __next__(self) -> Tensor:
        if self.perm is None or self.pos + self.batch_size > self.n:
            self.perm = torch.randperm(self.n, generator=self.generator)
            self.pos = 0
        idx = self.perm[self.pos : self.pos + self.batch_size]
        self.pos += self.batch_size
        return idx

    def state_dict(self) -> dict:
        return {"generator": self.generator.get_state(), "perm": self.perm, "pos": self.pos}

    def load_state_dict(self, state: dict) -> None:
        self.generator.set_state(state["generator"])
        self.perm, self.pos = state["perm"], int(state["pos"])


def joint_parameters(*modules: nn.Module) -> list[nn.Parameter]:
    """Parameters of several modules, each once (they may share a submodule)."""
    seen: dict[int, nn.Parameter] = {}
    for m in modules:
        for p in m.parameters():
            seen.setdefault(id(p), p)
    return list(seen.values())


#: quantile levels of the deterministic validation objective: the expectation over q of the
#: 1-D friction by the midpoint rule in probability (any family with an icdf)
VAL_NODES = 32


def validation_loss(model, guide, data: TireData, nodes: int = VAL_NODES,
                    mu_label: Tensor | None = None, supervised_weight: float = 0.0) -> float:
    """The training objective on held-out rows, per row, deterministic: -E_q[log p(F, mu) -
    log q(mu)] by ``nodes`` quantile nodes of each row's q (its icdf at (k + 0.5) / nodes),
    with labelled rows (``mu_label`` finite) under their informative prior and label-updated
    q, plus ``supervised_weight`` times the labelled term -log q(mu_GT | F), as in training.
    Unlike a one-particle Monte Carlo ELBO (noise about 0.015 nats/row on 20k rows) it has no
    sampling noise, and unlike the unlabelled ELBO alone it does not rise while the objective
    being trained still falls (measured on the small dataset: best at step 750, then up)."""
    taus = (torch.arange(nodes, dtype=torch.float64) + 0.5) / nodes
    elbo, sup, n_lab = 0.0, 0.0, 0
    with torch.no_grad():
        for i in range(0, len(data), 4096):
            d = data.subset(torch.arange(i, min(i + 4096, len(data))))
            idx = torch.arange(i, i + len(d))
            lab = None if mu_label is None else mu_label[idx]
            q = guide.posterior(d.inputs, d.obs, index=idx, mu_label=lab)
            mu = q.icdf(taus[:, None].to(d.inputs.dtype).expand(-1, len(d)))
            lj = model.log_joint(mu, d.inputs, d.obs, lab)
            elbo += float((lj - q.log_prob(mu)).mean(0).sum())
            if supervised_weight > 0 and lab is not None:
                total, count = _labelled_log_q(guide, d.inputs, d.obs, idx, lab)
                sup, n_lab = sup + float(total), n_lab + count
    loss = -elbo / len(data)
    if n_lab:
        loss -= supervised_weight * sup / n_lab
    return loss


def _labelled_log_q(guide, inputs: Tensor, obs: Tensor, index: Tensor, mu_label: Tensor,
                    ) -> tuple[Tensor, int]:
    """(sum of log q(mu_GT | F) over the labelled rows, their number): Kingma et al.'s
    labelled term, for training and validation alike."""
    lab = torch.isfinite(mu_label)
    if not bool(lab.any()):
        return torch.zeros(()), 0
    q = guide.posterior(inputs[lab], obs[lab], index=index[lab])
    return q.log_prob(mu_label[lab]).sum(), int(lab.sum())


def _grad_norm(opt) -> float:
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


def _diverged(step: int, what: str, value: float, lr: float) -> TrainingError:
    return TrainingError(
        f"training diverged: {what} is {value:.6g} at step {step}; the learning rate "
        f"({lr:g}) is likely too high, try --lr {lr / 10:g} (or check the data for outliers)")


@contextlib.contextmanager
def frozen(module: nn.Module):
    """``module``'s parameters without gradients inside the block (a model held fixed while
    a guide is fitted to it: its log density still passes gradients to mu), the ones that
    wanted gradients restored after."""
    params = [p for p in module.parameters() if p.requires_grad]
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p in params:
            p.requires_grad_(True)


@contextlib.contextmanager
def _support_kept(step: Callable[[], int], lr: float):
    """A distribution's parameter outside its support once training has begun (torch's
    argument validation: a scale that underflowed to 0, a NaN location) is a divergence:
    raised as :class:`TrainingError` (exit 1, nothing written), not as a user's mistake.
    At step 1, before any update, it is a part's own error and passes through."""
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


@dataclass
class _State:
    """Everything that changes during a fit; what a checkpoint stores."""

    stopper: EarlyStopping
    step: int = 0
    running: float | None = None
    res: FitResult = field(default_factory=FitResult)


def _rng_state() -> dict:
    st = pyro.util.get_rng_state()
    name, keys, pos, has_gauss, cached = st["numpy"]
    # plain types only, so the checkpoint loads with torch.load(weights_only=True)
    return {"torch": st["torch"], "random": st["random"],
            "numpy": [name, keys.tolist(), pos, has_gauss, cached]}


def _set_rng_state(st: dict) -> None:
    import numpy as np

    name, keys, pos, has_gauss, cached = st["numpy"]
    pyro.util.set_rng_state({"torch": st["torch"], "random": st["random"],
                             "numpy": (name, np.asarray(keys, dtype=np.uint32), pos, has_gauss,
                                       cached)})


def _save_checkpoint(path: Path, state: _State, model, guide, opt, batches: Minibatches,
                     meta: dict, sched, guide_built: dict | None = None) -> None:
    from rfe_pyro.data.validation import atomic_path

    blob = {"meta": meta, "step": state.step, "running": state.running,
            "stopper": state.stopper.state_dict(), "res": state.res.to_dict(),
            "model": model.state_dict(), "guide": guide.state_dict(),
            "opt": opt.state_dict(), "batches": batches.state_dict(), "rng": _rng_state(),
            "sched": sched.state_dict(),
            **({"guide_built": guide_built} if guide_built is not None else {})}
    with atomic_path(path) as tmp:
        torch.save(blob, tmp)


def load_checkpoint(path: str | Path) -> dict:
    """A checkpoint written by :func:`fit` (weights-only unpickling)."""
    return torch.load(path, weights_only=True, map_location="cpu")


def _restore(blob: dict, model, guide, opt, batches: Minibatches, stopper: EarlyStopping,
             ) -> _State:
    model.load_state_dict(blob["model"])
    guide.load_state_dict(blob["guide"])
    opt.load_state_dict(blob["opt"])
    batches.load_state_dict(blob["batches"])
    stopper.load_state_dict(blob["stopper"])
    _set_rng_state(blob["rng"])
    return _State(stopper, step=blob["step"], running=blob["running"],
                  res=FitResult(**blob["res"]))


def _svi_loss(elbo, model, guide, data: TireData, mu_label: Tensor, idx: Tensor,
              supervised_weight: float) -> Tensor:
    n = len(data)
    loss = elbo.differentiable_loss(model, guide, data.inputs[idx], data.obs[idx],
                                    mu_label=mu_label[idx], index=idx, num_data=n) / n
    if supervised_weight > 0:
        total, count = _labelled_log_q(guide, data.inputs[idx], data.obs[idx], idx,
                                       mu_label[idx])
        if count:
            loss = loss - supervised_weight * total / count
    return loss


def _cut_step(elbo, model, guide, data: TireData, mu_label: Tensor, hidden: Tensor,
              idx: Tensor, supervised_weight: float, guide_term: bool = True) -> Tensor:
    """One backward pass of the cut objective; returns its value (per row, as the joint).

    The model's term is the labelled rows' objective (their share of the minibatch); the
    guide's term is the unlabelled ELBO of every row of the minibatch, its labels hidden
    (``hidden``: all NaN, like ``mu_label``), whose gradient goes to the guide's parameters
    only. ``guide_term`` False leaves that term out (a refit follows: ``warm_start``)."""
    lab = torch.isfinite(mu_label[idx])
    share = float(lab.float().mean())
    guide_params = [p for p in guide.parameters() if p.requires_grad]
    loss = torch.zeros(())
    grads: tuple = (None,) * len(guide_params)
    if guide_term:
        guide_loss = _svi_loss(elbo, model, guide, data, hidden, idx, 0.0)
        grads = torch.autograd.grad(guide_loss, guide_params, allow_unused=True)
        loss = guide_loss.detach()
    if share > 0:
        lab_idx = idx[lab]
        model_loss = share * _svi_loss(elbo, model, guide, data, mu_label, lab_idx,
                                       supervised_weight)
        model_loss.backward()
        loss = loss + model_loss.detach()
    for p, g in zip(guide_params, grads, strict=True):
        if g is not None:
            p.grad = g if p.grad is None else p.grad + g
    return loss


def labelled_validation_loss(model, guide, data: TireData, mu_label: Tensor,
                             supervised_weight: float = 0.0) -> float:
    """The labelled held-out rows' objective alone (deterministic): under the cut, what the
    tire model learns from."""
    lab = torch.isfinite(mu_label)
    if not bool(lab.any()):
        raise ValueError("validate_on 'labelled' needs labelled validation rows")
    return validation_loss(model, guide, data.subset(torch.nonzero(lab).squeeze(1)),
                           mu_label=mu_label[lab], supervised_weight=supervised_weight)


def cut_validation_loss(model, guide, data: TireData, mu_label: Tensor,
                        supervised_weight: float = 0.0) -> float:
    """The cut objective on held-out rows, deterministic: the labelled rows' objective
    (weighted by their share) plus every row's unlabelled -ELBO."""
    lab = torch.isfinite(mu_label)
    loss = validation_loss(model, guide, data)
    if bool(lab.any()):
        loss += float(lab.float().mean()) * validation_loss(
            model, guide, data.subset(torch.nonzero(lab).squeeze(1)), mu_label=mu_label[lab],
            supervised_weight=supervised_weight)
    return loss


def _check_val(st: _State, v: float, step: int, config: TrainConfig, model, guide) -> bool:
    """Record a validation loss; True when early stopping says stop."""
    if not math.isfinite(v):
        raise _diverged(step, "the validation -ELBO", v, config.lr)
    st.res.val_steps.append(step)
    st.res.val_loss.append(v)
    stop = st.stopper.update(v, step, lambda: (copy.deepcopy(model.state_dict()),
                                               copy.deepcopy(guide.state_dict())))
    st.res.best_step = st.stopper.best_step
    return stop


def plateau_schedule(opt: torch.optim.Optimizer, config: TrainConfig,
                     ) -> torch.optim.lr_scheduler.ReduceLROnPlateau:
    """The learning-rate schedule of both phases, stepped once per validation check: the
    rate falls by ``lr_factor`` after ``lr_patience`` checks without a gain of 1e-4
    nats/row (the early stopping's ``min_delta``), so the last checks before early stopping
    refine instead of bouncing."""
    return torch.optim.lr_scheduler.ReduceLROnPlateau(
        opt, factor=config.lr_factor, patience=config.lr_patience,
        threshold=EarlyStopping.min_delta, threshold_mode="abs")


def _split_and_label(data: TireData, val: TireData | None, config: TrainConfig,
                     ) -> tuple[TireData, TireData | None, Tensor]:
    """Hold out validation runs (at most ``val_rows`` rows) and label a fraction of the rest."""
    if config.labelled_fraction > 0 and not torch.isfinite(data.mu).any():
        raise ValueError("labelled_fraction > 0 needs ground-truth mu in the training data")
    if val is None and config.val_fraction > 0:
        data, val = data.split_runs(config.val_fraction, seed=config.seed)
    if val is not None and len(val) > config.val_rows:
        g = torch.Generator().manual_seed(config.seed + 1)
        val = val.subset(torch.randperm(len(val), generator=g)[: config.val_rows])
    return data, val, label_rows(data.mu, config.labelled_fraction, config.seed)


def _check_learned(res: FitResult, stopper: EarlyStopping, config: TrainConfig,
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
    data, val, mu_label = _split_and_label(data, None, config)
    labels = None if val is None else label_rows(val.mu, config.labelled_fraction,
                                                 config.seed + 2)
    return data, val, mu_label, labels


def fit_guide(model: nn.Module, guide: nn.Module, data: TireData, val: TireData | None,
              config: TrainConfig, starts: Sequence[tuple[str, dict]] | None = None,
              workers: int = 1) -> dict:
    """Fit ``guide`` to ``model``'s exact posterior, the model frozen, by the mass-covering
    KL: ``config.guide_fit`` "exact" minimizes the cross-entropy -E_p[log q(mu | F)] over
    the training rows, whose grid posteriors are computed once; "simulated" minimizes
    -log q(mu | F) over fresh draws (mu, F) from the model at the training rows' states
    (:class:`SimulatedPosteriorFit`), plus ``config.reverse_kl`` times the mode-seeking
    KL. Adam with the same schedule and early stopping on the validation rows' cross-entropy
    to their exact posteriors (deterministic) either way, plus the same weight times their
    -ELBO (:func:`validation_loss`); the best guide is kept. With ``config.guide_restarts``
    > 1 the refit runs once more from each re-initialized start (:func:`reinitialized`).

    ``starts``: the named guides (name, state dict) to refit from, in order (by default
    the guide as it is); the re-initialized starts follow, each of the first named guide.
    With more than one start the one with the lowest validation objective is kept, and its
    history gains ``starts`` (each start's name, best validation objective, steps,
    seconds and envelope KL), ``chosen`` (its index) and ``workers``, and its ``seconds``
    are the wall time of all the starts. Every start draws the same random
    stream, so the starts differ only where they start and the kept one is, byte for byte,
    the refit that start alone gives; the stream is left where the kept start left it.
    ``workers`` > 1 runs the starts side by side in that many spawned processes (with this
    process's intra-op threads each), the same bytes as one after another: the starts are
    independent given the stream (a model or guide defined in a notebook's ``__main__``
    runs here). Returns the kept refit's history, with its ``envelope_check``
    (:func:`~rfe_pyro.inference.envelope_check.run_envelope_check`: the guide against its
    model's exact posterior over the envelope of the training and held-out rows' states,
    the stream untouched); raises :class:`TrainingError` when a start does not improve."""
    named = list(starts) if starts is not None else [("given", guide.state_dict())]
    if not named:
        raise ValueError("starts must name at least one guide to refit from")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if len(named) == 1 and config.guide_restarts == 1:
        guide.load_state_dict(named[0][1])
        return _refit(model, guide, data, val, config)
    if val is None:  # the starts are told apart by their held-out objective
        raise ValueError("more than one refit start needs held-out rows (val) to choose one")
    # (name, state, seed of its re-initialization or None); the first named state is copied
    # because the guide's own state dict, which it may be, changes as the first start trains
    initial = copy.deepcopy(named[0][1])
    plan = [(name, state, None) for name, state in named] + [
        (f"re-initialized {k}", initial, config.seed + RESTART_SEED * k)
        for k in range(1, config.guide_restarts)]
    stream = torch.get_rng_state()
    t0 = time.perf_counter()
    workers = min(workers, len(plan))
    if workers > 1 and not spawnable(model, guide):  # pickled only when it would be sent
        workers = 1
    if workers > 1:
        sent = module_bytes((model, guide))
        tasks = [(sent, state, seed, stream, data, val, config, torch.get_num_threads(), i)
                 for i, (_, state, seed) in enumerate(plan)]
        with spawn_pool(workers) as pool:
            results = list(pool.map(_start_worker, tasks))
    else:
        results = [_start(model, guide, data, val, config, state, seed, stream)
                   for _, state, seed in plan]
    done = [{"start": name, "best_val": out["best_val"], "steps_run": out["steps_run"],
             "best_step": out["best_step"], "seconds": out["seconds"],
             "envelope_kl": out["envelope_check"]["envelope_kl_mean"]}
            for (name, _, _), (out, _, _) in zip(plan, results, strict=True)]
    kept = min(range(len(done)), key=lambda i: (done[i]["best_val"], i))  # the first of ties
    out, state, after = results[kept]
    guide.load_state_dict(state)
    torch.set_rng_state(after)
    # the wall time (each start's own is in ``starts``): side by side, less than their sum
    return {**out, "starts": done, "chosen": kept, "workers": workers,
            "seconds": time.perf_counter() - t0}


def _start(model: nn.Module, guide: nn.Module, data: TireData, val: TireData,
           config: TrainConfig, state: dict, seed: int | None, stream: Tensor,
           position: int | None = None) -> tuple[dict, dict, Tensor]:
    """One start of a refit from several: ``guide`` from ``state`` (re-initialized under
    ``seed`` if given), the stream set to ``stream``. Returns its history, the refitted
    guide's state (a copy) and the stream where it left it."""
    guide.load_state_dict(state)
    if seed is not None:
        reinitialized(guide, seed)
    torch.set_rng_state(stream)
    out = _refit(model, guide, data, val, config, position)
    return out, copy.deepcopy(guide.state_dict()), torch.get_rng_state()


def _start_worker(task: tuple) -> tuple[dict, dict, Tensor]:
    """:func:`_start` in a spawned process: the model and guide arrive as bytes."""
    sent, state, seed, stream, data, val, config, threads, position = task
    torch.set_num_threads(threads)
    model, guide = module_from_bytes(sent)
    return _start(model, guide, data, val, config, state, seed, stream, position)


def _refit_starts(start: str, trained: dict, built: dict | None) -> list[tuple[str, dict]]:
    """The named starts of the guide's refit that ``start`` (``TrainConfig.guide_start``)
    asks for, from the guide as the first phase left it and as it was built."""
    return {"trained": [("trained", trained)], "built": [("built", built)],
            "both": [("trained", trained), ("built", built)]}[start]


def refit_objective(model: nn.Module, guide: nn.Module, val: TireData, config: TrainConfig,
                    targets: tuple[Tensor, Tensor] | None = None) -> float:
    """The guide refit's held-out objective (what its early stopping and its starts are
    judged by), nats/row: the cross-entropy to the rows' exact posteriors on their grid
    ``targets`` (:meth:`ExactPosteriorFit.targets`, computed here when not given) plus
    ``config.reverse_kl`` times their -ELBO. Deterministic: no draws."""
    exact = ExactPosteriorFit()
    vt = targets if targets is not None else exact.targets(model, val.inputs, val.obs)
    with torch.no_grad():
        v = float(sum(float(exact.cross_entropy(
            guide, val.inputs[i: i + 4096], val.obs[i: i + 4096], vt[0][:, i: i + 4096],
            vt[1][:, i: i + 4096])) * min(4096, len(val) - i)
            for i in range(0, len(val), 4096)) / len(val))
    # the stopping watches what is trained: with the mode-seeking term, early steps that
    # move q's mass off where p has none raise the cross-entropy while the sum falls
    return v + (config.reverse_kl * validation_loss(model, guide, val)
                if config.reverse_kl else 0.0)  # > 0 only with the simulated refit


def _refit(model: nn.Module, guide: nn.Module, data: TireData, val: TireData | None,
           config: TrainConfig, position: int | None = None) -> dict:
    """One start of :func:`fit_guide` (``position``: its progress bar's line, for starts
    side by side)."""
    exact = ExactPosteriorFit()
    simulated = config.guide_fit == "simulated"
    t0 = time.perf_counter()
    nodes, w = (None, None) if simulated else exact.targets(model, data.inputs, data.obs)
    vt = exact.targets(model, val.inputs, val.obs) if val is not None else None

    def val_loss() -> float:
        return refit_objective(model, guide, val, config, vt)

    opt = torch.optim.Adam([p for p in guide.parameters() if p.requires_grad], lr=config.lr)
    sched = plateau_schedule(opt, config)
    stopper = EarlyStopping(config.patience)
    batches = Minibatches(len(data), config.batch_size, config.seed + 3)
    held_out = val.inputs if val is not None else None  # their states, not their labels
    envelope = (StateEnvelope(data.inputs, held_out) if config.guide_states == "envelope"
                else AdaptiveEnvelope(data.inputs, held_out)
                if config.guide_states == "adaptive" else None)
    out = {"objective": ("-log q on draws from the model (mu from its prior, F from its "
                         "likelihood, at the training rows' states"
                         + ("" if config.guide_states == "rows" else
                            ", half of each batch over the envelope, drawn half evenly and "
                            "half by the guide's KL there" if config.guide_states == "adaptive"
                            else f", half of each batch at {config.guide_states} states") + ")"
                         + (f" + {config.reverse_kl:g} x KL(q || p) by one draw from q"
                            if config.reverse_kl else "")
                         if simulated else
                         "cross-entropy to the model's exact posterior") + ", nats/row",
           "validation": "cross-entropy to the held-out rows' exact posteriors (grid, "
                         f"{exact.coarse} + {exact.fine} nodes)"
                         + (f" + {config.reverse_kl:g} x their -ELBO (KL(q || p) - log p(F), "
                            f"{VAL_NODES} quantile nodes of q)"
                            if config.reverse_kl else "") + ", nats/row",
           "val_steps": [], "val_loss": [],
           "val_loss0": val_loss() if val is not None else None, "stopped_early": False}
    limit = config.guide_steps or config.steps
    bar = tqdm(range(1, limit + 1), desc="guide fit" if position is None
               else f"guide fit {position + 1}", disable=not config.progress, mininterval=0.5,
               position=position)
    step = 0
    with _support_kept(lambda: step, config.lr), frozen(model):
        for step in bar:
            idx = next(batches)
            if simulated:
                states = data.inputs[idx]
                if envelope is not None:
                    if config.guide_states == "adaptive" and (step == 1
                                                              or step % ADAPTIVE_EVERY == 0):
                        envelope.refresh(model, guide, ADAPTIVE_SEED + step)
                    states = envelope.replace(states)
                elif config.guide_states != "rows":
                    states = SimulatedPosteriorFit.recombined(
                        states, mirror=config.guide_states == "mirrored")
                loss = SimulatedPosteriorFit.loss(model, guide, states, config.reverse_kl)
            else:
                loss = exact.cross_entropy(guide, data.inputs[idx], data.obs[idx], nodes[:, idx],
                                           w[:, idx], index=idx)
            if not math.isfinite(loss.item()):
                raise _diverged(step, "the guide's refit objective", loss.item(), config.lr)
            opt.zero_grad()
            loss.backward()
            opt.step()
            if val is not None and (step % config.val_every == 0 or step == limit):
                v = val_loss()
                out["val_steps"].append(step)
                out["val_loss"].append(v)
                sched.step(v)
                bar.set_postfix(val=f"{v:.4f}")
                if stopper.update(v, step, lambda: copy.deepcopy(guide.state_dict())):
                    out["stopped_early"] = True
                    break
    bar.close()
    if stopper.best_state is not None:
        if stopper.best >= out["val_loss0"]:
            # measured: on the 10 training runs of the small scale neither refit reached
            # the held-out runs (best -0.25 against -0.39 nats/row before, both refits)
            raise TrainingError("the guide's fit to its model's exact posterior did not "
                                f"improve the held-out rows' cross-entropy ({stopper.best:.6g} "
                                f"vs {out['val_loss0']:.6g} nats/row before it); lower the "
                                "learning rate, raise --patience, or, with few training runs, "
                                "keep --guide-fit elbo")
        guide.load_state_dict(stopper.best_state)
    out.update(steps_run=step, best_step=stopper.best_step or step,
               # the kept guide's objective (gains below min_delta keep an earlier state)
               best_val=stopper.best if stopper.best_state is not None else None,
               seconds=time.perf_counter() - t0)
    # beyond the held-out rows, which the validation sees: over the envelope of the training
    # and held-out rows' states (its own random stream; about a second, not in the seconds)
    out["envelope_check"] = run_envelope_check(model, guide, data.inputs,
                                               held_out=held_out).to_dict()
    if out["val_loss"]:  # judged like the model's fit: a refit cut short is not a result
        out["convergence"] = judge_curve(out["val_loss"], out["val_steps"],
                                         out["stopped_early"], out["best_step"],
                                         config.converged_slope)
    return out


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
    (:func:`fit_guide`; the same bytes with any number). Raises :class:`TrainingError` when
    the loss becomes non-finite or the best validation loss is no better than before
    training.
    """
    check_prior_calibration(model, config)
    check_maneuvers(model.prior, data)
    torch.manual_seed(config.seed)
    pyro.set_rng_seed(config.seed)
    data, val, mu_label = _split_and_label(data, val, config)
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
        st = _restore(resume, model, guide, opt, batches, stopper)
        sched.load_state_dict(resume["sched"])
        built = resume.get("guide_built")
        if config.guide_start != "trained" and built is None:
            raise ValueError("this checkpoint does not hold the guide as built, which "
                             f"guide_start {config.guide_start!r} refits from: train again "
                             "without resuming")
    else:
        # the refit's start, when it is the guide as given (the first phase moves it)
        built = copy.deepcopy(guide.state_dict()) if config.guide_start != "trained" else None
        st = _State(stopper)
        if val is not None:
            st.res.val_loss0 = val_fn(model, guide, val, **val_kw)
    res = st.res
    seconds0 = res.seconds
    bar = tqdm(range(st.step + 1, config.steps + 1), desc="SVI", disable=not config.progress,
               mininterval=0.5, initial=st.step, total=config.steps)
    stop = False
    with _support_kept(lambda: step, config.lr):
        for step in bar:
            opt.zero_grad()
            if config.cut:
                value = _cut_step(elbo, model, guide, data, mu_label, hidden, next(batches),
                                  config.supervised_weight, config.warm_start).item()
            else:
                loss = _svi_loss(elbo, model, guide, data, mu_label, next(batches),
                                 config.supervised_weight)
                value = loss.item()
                if math.isfinite(value):
                    loss.backward()
            if not math.isfinite(value):
                raise _diverged(step, "the training loss", value, config.lr)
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
                _save_checkpoint(Path(checkpoint), st, model, guide, opt, batches,
                                 {"seed": config.seed}, sched, built)
            if on_step is not None:
                on_step(step, value)
            if stop:
                res.stopped_early = True
                break
    bar.close()
    _check_learned(res, stopper, config, (_runs(data), _runs(val) if val is not None else 0))
    best = stopper.best_state
    if best is not None:
        model.load_state_dict(best[0])
        guide.load_state_dict(best[1])
        res.best_val = stopper.best
    else:
        res.best_step = res.steps_run
    # the gradients of the last step are still in .grad (zeroed only before a backward)
    res.convergence = convergence_report(res, config, _grad_norm(opt))
    if config.guide_fit in GUIDE_REFITS:
        res.prior_calibration = calibrate_prior(
            model.prior, val, val_kw.get("mu_label"), data, mu_label,
            schedule=run_learning_rates(config.lr, config.val_every, res.lr,
                                        max(res.best_step, 1)),
            batch_size=config.batch_size, seed=config.seed)
        res.guide_fit = fit_guide(model, guide, data, val, config, _refit_starts(
            config.guide_start, guide.state_dict(), built), workers)
    res.seconds = seconds0 + time.perf_counter() - t0
    return res
