"""The registry of guide families and the spec that names one, for configs, the CLI and runs.

A user adds a family with ``@register_guide("name")``: a class or function whose keyword
arguments are either the user's (recorded as JSON in ``GuideSpec.guide_args``) or context the
builder supplies: ``normalizer``, ``prior`` (the model's), ``label_sigma``, ``label_update``
(a :class:`LabelUpdate` or None), ``num_rows``, ``hidden``, ``activation``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

from rfe_pyro.data.schema import MU_LOC, MU_SCALE
from rfe_pyro.nets import ACTIVATIONS, Normalizer, check_hidden
from rfe_pyro.parts import Registry

from .amortized import (
    AmortizedBoundedGuide,
    AmortizedFlowGuide,
    AmortizedMixtureGuide,
    AmortizedNormalGuide,
    LabelUpdate,
)
from .per_row import PerRowGuide
from .protocols import Guide

__all__ = ["GuideSpec", "build_guide", "guide_spec_from_dict", "GUIDES", "register_guide"]

GUIDES = Registry("guide", context=("normalizer", "prior", "label_sigma", "label_update",
                                    "num_rows", "hidden", "activation"))
register_guide = GUIDES.register


def _bounded(prior) -> bool:
    return all(abs(x) != float("inf") for x in prior.support)


@register_guide("amortized", builtin=True)
def amortized_normal(normalizer: Normalizer, prior, hidden, activation,
                     label_update: LabelUpdate | None) -> AmortizedNormalGuide:
    """The paper's amortized Normal encoder (unbounded priors)."""
    if _bounded(prior):
        raise ValueError(f"prior support {prior.support} is bounded: use guide 'bounded', "
                         "whose samples stay inside it (a Normal guide would leave the support)")
    return AmortizedNormalGuide(normalizer, hidden, activation, label_update)


@register_guide("bounded", builtin=True)
def amortized_bounded(normalizer: Normalizer, prior, hidden, activation,
                      label_update: LabelUpdate | None) -> AmortizedBoundedGuide:
    """An amortized TruncatedNormal on the prior's support (bounded priors)."""
    if not _bounded(prior):
        raise ValueError("the bounded guide needs a bounded prior (truncnormal or beta)")
    low, high = prior.support
    return AmortizedBoundedGuide(normalizer, low, high, hidden, activation, label_update)


def _unbounded_only(name: str, prior) -> None:
    if _bounded(prior):
        raise ValueError(f"the {name} guide lives on the real line, but the prior's support "
                         f"{prior.support} is bounded: use guide 'bounded', or a Normal prior")


@register_guide("mixture", builtin=True)
def amortized_mixture(normalizer: Normalizer, prior, hidden, activation,
                      label_update: LabelUpdate | None, components: int = 3,
                      ) -> AmortizedMixtureGuide:
    """An amortized mixture of ``components`` Normals (unbounded priors)."""
    _unbounded_only("mixture", prior)
    return AmortizedMixtureGuide(normalizer, int(components), hidden, activation, label_update)


@register_guide("flow", builtin=True)
def amortized_flow(normalizer: Normalizer, prior, hidden, activation,
                   label_update: LabelUpdate | None, bins: int = 8, bound: float = 3.0,
                   ) -> AmortizedFlowGuide:
    """An amortized conditional spline flow with ``bins`` bins on [-bound, bound] (in
    standard units of its base Normal; unbounded priors)."""
    _unbounded_only("flow", prior)
    return AmortizedFlowGuide(normalizer, int(bins), float(bound), hidden, activation,
                              label_update)


@register_guide("per-row", builtin=True)
def per_row(num_rows: int | None) -> PerRowGuide:
    """Free (loc, scale) per row: the non-amortized reference."""
    if num_rows is None:
        raise ValueError("the per-row guide needs num_rows")
    return PerRowGuide(num_rows)


@dataclass(frozen=True)
class GuideSpec:
    """``guide``: a registered family (built-in: amortized | bounded | mixture | flow |
    per-row) and its
    ``guide_args``. ``label_update``: labelled rows fold their informative prior into q in
    closed form (:class:`LabelUpdate`; needs a prior with a Gaussian kernel), so the encoder
    learns the unlabelled posterior from every row. False: the paper's guide."""

    guide: str = "amortized"
    hidden: tuple[int, ...] = (20, 100)
    activation: str = "tanh"
    label_update: bool = True
    guide_args: dict[str, Any] = field(default_factory=dict)
    imports: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        imports = dict(self.imports)
        GUIDES.validate(self.guide, self.guide_args, imports.get("guide"))
        path = GUIDES.import_path(self.guide)
        if path is not None:
            imports["guide"] = path
        object.__setattr__(self, "imports", imports)
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}")
        object.__setattr__(self, "hidden", tuple(self.hidden))
        check_hidden(self.hidden, "the guide's hidden sizes (--guide-hidden)")
        object.__setattr__(self, "guide_args", dict(self.guide_args))

    def to_dict(self) -> dict:
        return asdict(self)


def guide_spec_from_dict(d: dict) -> GuideSpec:
    """Inverse of :meth:`GuideSpec.to_dict` (e.g. from config.json)."""
    return GuideSpec(**{**d, "hidden": tuple(d.get("hidden", (20, 100)))})


def build_guide(spec: GuideSpec, normalizer: Normalizer, prior: object,
                label_sigma: Callable | None = None, num_rows: int | None = None) -> Guide:
    """A guide for the model's ``prior``. With ``label_update``, labelled rows are updated
    in closed form, which needs the prior's Gaussian kernel (``gaussian_params``, or
    ``gaussian_kernel(inputs)`` per row for a prior that depends on the state); a prior
    without one is refused rather than silently trained another way."""
    update = None
    kernel = getattr(prior, "gaussian_kernel", None)
    if spec.label_update and label_sigma is not None and kernel is not None:
        update = LabelUpdate(MU_LOC, MU_SCALE, label_sigma, kernel)
    elif spec.label_update and label_sigma is not None:
        params = getattr(prior, "gaussian_params", None)
        if params is None:
            raise ValueError(f"the {type(prior).__name__} has no Gaussian kernel, so labelled "
                             "rows cannot be updated in closed form: set label_update=False "
                             "(CLI: --paper-guide)")
        update = LabelUpdate(float(params[0]), float(params[1]), label_sigma)
    guide = GUIDES.build(spec.guide, spec.guide_args, spec.imports.get("guide"),
                         normalizer=normalizer, prior=prior, label_sigma=label_sigma,
                         label_update=update, num_rows=num_rows, hidden=spec.hidden,
                         activation=spec.activation)
    if not isinstance(guide, Guide):
        missing = [m for m in ("posterior", "forward") if not hasattr(guide, m)]
        raise TypeError(f"guide {spec.guide!r} ({type(guide).__name__}) is not a Guide: it "
                        f"lacks {', '.join(missing)}")
    return guide
