"""Named guides and a builder, for configs, the CLI and saved runs."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from rfe_pyro.nets import ACTIVATIONS, Normalizer

from .amortized import AmortizedBoundedGuide, AmortizedNormalGuide, LabelUpdate
from .per_row import PerRowGuide

__all__ = ["GuideSpec", "build_guide", "guide_spec_from_dict", "GUIDES"]

GUIDES = ("amortized", "bounded", "per-row")


@dataclass(frozen=True)
class GuideSpec:
    """``guide``: amortized (Normal, the paper's) | bounded (TruncatedNormal on the prior's
    support) | per-row (non-amortized; needs the number of rows).

    ``label_update``: labelled rows fold their informative prior into q in closed form
    (:class:`LabelUpdate`; Normal and truncated-Normal priors), so the encoder learns the
    unlabelled posterior from every row. False: the paper's guide, the same q on all rows.
    """

    guide: str = "amortized"
    hidden: tuple[int, ...] = (20, 100)
    activation: str = "tanh"
    label_update: bool = True

    def __post_init__(self) -> None:
        if self.guide not in GUIDES:
            raise ValueError(f"guide must be one of {list(GUIDES)}, got {self.guide!r}")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}")
        object.__setattr__(self, "hidden", tuple(self.hidden))


def guide_spec_from_dict(d: dict) -> GuideSpec:
    """Inverse of ``dataclasses.asdict`` (e.g. from config.json)."""
    return GuideSpec(**{**d, "hidden": tuple(d.get("hidden", (20, 100)))})


def build_guide(spec: GuideSpec, normalizer: Normalizer, prior: object,
                label_sigma: Callable | None = None, num_rows: int | None = None):
    """A guide for the model's ``prior`` (anything with ``support``; with ``loc`` and
    ``scale`` too, labelled rows can be updated in closed form). Refuses a mismatch that
    would put guide samples outside the prior's support."""
    support = prior.support
    bounded = all(abs(x) != float("inf") for x in support)
    update = None
    if spec.label_update and label_sigma is not None and hasattr(prior, "loc") and hasattr(
            prior, "scale"):
        update = LabelUpdate(float(prior.loc), float(prior.scale), label_sigma)
    if spec.guide == "bounded":
        if not bounded:
            raise ValueError("the bounded guide needs a bounded prior (truncnormal or beta)")
        return AmortizedBoundedGuide(normalizer, support[0], support[1], spec.hidden,
                                     spec.activation, update)
    if bounded:
        raise ValueError(f"prior support {support} is bounded: use guide 'bounded', whose "
                         "samples stay inside it (a Normal guide would leave the support)")
    if spec.guide == "amortized":
        return AmortizedNormalGuide(normalizer, spec.hidden, spec.activation, update)
    if num_rows is None:
        raise ValueError("the per-row guide needs num_rows")
    return PerRowGuide(num_rows)
