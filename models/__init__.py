"""Pyro models of tire forces: priors on friction, likelihood families, decoders.

>>> from models import ModelSpec, build_model
"""

from .decoders import HybridDecoder, MagicFormulaDecoder, MLPDecoder
from .likelihoods import GaussianLikelihood, StudentTLikelihood
from .priors import BetaPrior, LabelSigma, NormalPrior, TruncatedNormalPrior
from .spec import ModelSpec, build_model
from .tire_model import TireModel

__all__ = ["TireModel", "ModelSpec", "build_model", "MLPDecoder", "MagicFormulaDecoder",
           "HybridDecoder", "GaussianLikelihood", "StudentTLikelihood", "NormalPrior",
           "TruncatedNormalPrior", "BetaPrior", "LabelSigma"]
