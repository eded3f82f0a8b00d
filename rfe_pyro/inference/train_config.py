"""The settings of :func:`~rfe_pyro.inference.svi.fit` (:class:`TrainConfig`, validated when
built), the names its fields take, and the error of a fit that is not a result."""

from __future__ import annotations

import math
from dataclasses import dataclass

from rfe_pyro.fields import check_kinds

__all__ = ["TrainConfig", "TrainingError", "ELBOS", "VALIDATE_ON", "GUIDE_REFITS", "GUIDE_STATES",
           "GUIDE_STARTS", "RESTART_SEED", "ADAPTIVE_EVERY", "ADAPTIVE_SEED"]

#: the training objectives by name (see :func:`~rfe_pyro.inference.losses.make_elbo`)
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
#: the cut fit's refits of the guide to its frozen model's posterior (see
#: :func:`~rfe_pyro.inference.refit.fit_guide`)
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
    #: :class:`~rfe_pyro.inference.objectives.SimulatedPosteriorFit`); see
    #: :func:`~rfe_pyro.inference.refit.fit_guide`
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
    #: or "built" (as :func:`~rfe_pyro.inference.svi.fit` received it, the first phase undone).
    #: Without the warm start the first phase still moves the guide, through the labelled rows' ELBO
    #: (their q folded with the informative prior, :class:`~guides.amortized.LabelUpdate`), and away
    #: from the unlabelled rows' posterior: measured on the discrete seed-1 study run, the refit's
    #: held-out objective at its start 134 nats/row against 45 for the guide as built. "both" refits
    #: from each and keeps the one with the lower held-out objective: which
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
        check_kinds(self)  # a value of another kind is named before it is compared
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
