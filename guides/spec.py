"""Named guides and a builder, for configs, the CLI and saved runs."""

from __future__ import annotations

from dataclasses import dataclass

from rfe_pyro.nets import ACTIVATIONS, Normalizer

from .amortized import AmortizedBoundedGuide, AmortizedNormalGuide
from .per_row import PerRowGuide

__all__ = ["GuideSpec", "build_guide", "guide_spec_from_dict", "GUIDES"]

GUIDES = ("amortized", "bounded", "per-row")


@dataclass(frozen=True)
class GuideSpec:
    """``guide``: amortized (Normal, the paper's) | bounded (TruncatedNormal on the prior's
    support) | per-row (non-amortized; needs the number of rows)."""

    guide: str = "amortized"
    hidden: tuple[int, ...] = (20, 100)
    activation: str = "tanh"

    def __post_init__(self) -> None:
        if self.guide not in GUIDES:
            raise ValueError(f"guide must be one of {list(GUIDES)}, got {self.guide!r}")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}")
        object.__setattr__(self, "hidden", tuple(self.hidden))


def guide_spec_from_dict(d: dict) -> GuideSpec:
    """Inverse of ``dataclasses.asdict`` (e.g. from config.json)."""
    return GuideSpec(**{**d, "hidden": tuple(d.get("hidden", (20, 100)))})


def build_guide(spec: GuideSpec, normalizer: Normalizer,
                support: tuple[float, float] = (-float("inf"), float("inf")),
                num_rows: int | None = None):
    """A guide for a prior with the given ``support``; refuses a mismatch that would put
    guide samples outside the prior's support."""
    bounded = all(abs(x) != float("inf") for x in support)
    if spec.guide == "bounded":
        if not bounded:
            raise ValueError("the bounded guide needs a bounded prior (truncnormal or beta)")
        return AmortizedBoundedGuide(normalizer, support[0], support[1], spec.hidden,
                                     spec.activation)
    if bounded:
        raise ValueError(f"prior support {support} is bounded: use guide 'bounded', whose "
                         "samples stay inside it (a Normal guide would leave the support)")
    if spec.guide == "amortized":
        return AmortizedNormalGuide(normalizer, spec.hidden, spec.activation)
    if num_rows is None:
        raise ValueError("the per-row guide needs num_rows")
    return PerRowGuide(num_rows)
