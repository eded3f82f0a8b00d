"""Named recipes: a model, a guide and a training that belong together.

``rfe train`` starts from a recipe (``--recipe``, default :data:`DEFAULT_RECIPE`) and each
flag the user gives replaces one of its values; a notebook does the same with
:meth:`Recipe.specs`::

    model_spec, guide_spec, config = RECIPES["posterior"].specs(train={"steps": 4000})
    rfe_pyro.train_run(frame, "runs/mine", model_spec, guide_spec, config)

``posterior`` is the study's best row (docs/results.md, section "study, the refit from both
starts"): the tire model learned under the cut from every row's exact label (a Magic
Formula with an MLP residual and slip-dependent noise, a prior p(mu | state) mixed with the
population prior), then the guide (a six-component mixture with a 256-256-256 encoder)
fitted to that model's exact posterior on fresh draws from it, half of them over the rows'
envelope of states, by the mass-covering and the mode-seeking KL summed, twice: from the
guide as the tire model's fit left it and as built, the refit with the lower held-out
objective kept. ``paper`` is the paper's set-up, rfe_pyro's default before: one joint ELBO, half
the rows labelled, the MLP decoder and an amortized Normal guide.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from guides import GuideSpec
from models import ModelSpec
from models.priors import LabelSigma
from rfe_pyro.inference.train_config import TrainConfig

__all__ = ["Recipe", "RECIPES", "DEFAULT_RECIPE", "TRAIN_FIELDS"]

#: the training settings a recipe may set
TRAIN_FIELDS = ("cut", "labelled_fraction", "supervised_weight", "validate_on", "guide_fit",
                "guide_states", "warm_start", "reverse_kl", "guide_start",
                "guide_restarts")


@dataclass(frozen=True)
class Recipe:
    """Field values for :class:`~models.ModelSpec`, :class:`~guides.GuideSpec` and
    :class:`~rfe_pyro.inference.svi.TrainConfig`; the fields it leaves out keep their
    dataclass defaults (the paper's). Of the training it sets only how the labels and the
    guide's fit are used (:data:`TRAIN_FIELDS`): the budget (steps, batch, learning rate,
    seed) is the caller's."""

    summary: str
    model: Mapping[str, Any] = field(default_factory=dict)
    guide: Mapping[str, Any] = field(default_factory=dict)
    train: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if extra := sorted(set(self.train) - set(TRAIN_FIELDS)):
            raise ValueError(f"a recipe sets only {', '.join(TRAIN_FIELDS)} of the training, "
                             f"not {', '.join(extra)}")
        self.specs()  # every value valid, before anyone trains with it

    def specs(self, model: Mapping[str, Any] | None = None,
              guide: Mapping[str, Any] | None = None,
              train: Mapping[str, Any] | None = None
              ) -> tuple[ModelSpec, GuideSpec, TrainConfig]:
        """The three specs, each of the recipe's values replaced by the one given (a name
        replaced without its arguments drops the recipe's arguments for it: they belong to
        the part the recipe named)."""
        return (ModelSpec(**_merge(self.model, model or {}, ("prior", "likelihood", "decoder"))),
                GuideSpec(**_merge(self.guide, guide or {}, ("guide",))),
                TrainConfig(**{**self.train, **(train or {})}))


def _merge(base: Mapping[str, Any], given: Mapping[str, Any], parts: tuple[str, ...]) -> dict:
    out = {**base, **given}
    for part in parts:
        if part in given and f"{part}_args" not in given and given[part] != base.get(part):
            out.pop(f"{part}_args", None)
    return out


RECIPES: dict[str, Recipe] = {
    "posterior": Recipe(
        summary="the study's best row: the tire model learned under the cut from exact "
                "labels on every row (hybrid decoder with slip noise, state prior mixed with "
                "the population's, its weight cross-fitted where fewer than 10 runs are held "
                "out), then a six-component mixture guide fitted on draws "
                "from it, half over the rows' envelope of states, by the KL both ways, from "
                "the guide as the tire model's fit left it and as built, keeping the refit "
                "with the lower held-out objective",
        model={"prior": "state", "prior_args": {"min_scale": 0.08, "population_mix": True,
                                                "population_fit": "auto"},
               "decoder": "hybrid", "decoder_args": {"slip_noise": 0.1},
               "label_sigma": LabelSigma(high_excitation=0.005, low_excitation=0.005)},
        guide={"guide": "mixture", "guide_args": {"components": 6},
               "hidden": (256, 256, 256)},
        train={"cut": True, "labelled_fraction": 1.0, "supervised_weight": 0.0,
               "validate_on": "labelled", "guide_fit": "simulated",
               "guide_states": "envelope", "warm_start": False, "reverse_kl": 1.0,
               "guide_start": "both"}),
    "paper": Recipe(
        summary="the paper's set-up: one joint ELBO, half the rows labelled with "
                "N(mu_GT, sigma(state)^2), the MLP decoder, the amortized Normal guide"),
}

#: what ``rfe train`` uses when no ``--recipe`` is given
DEFAULT_RECIPE = "posterior"
