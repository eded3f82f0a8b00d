"""Pyro guides for the friction latent: amortized encoders and a per-row guide.

>>> from guides import GuideSpec, build_guide, register_guide
"""

from .amortized import (
                        AmortizedBoundedGuide,
                        AmortizedFlowGuide,
                        AmortizedMixtureGuide,
                        AmortizedNormalGuide,
                        LabelUpdate,
)
from .per_row import PerRowGuide
from .protocols import Guide
from .spec import GUIDES, GuideSpec, build_guide, guide_spec_from_dict, register_guide

__all__ = ["AmortizedNormalGuide", "AmortizedBoundedGuide", "AmortizedMixtureGuide",
           "AmortizedFlowGuide", "LabelUpdate", "PerRowGuide",
           "Guide", "GuideSpec", "build_guide", "guide_spec_from_dict", "GUIDES",
           "register_guide"]
