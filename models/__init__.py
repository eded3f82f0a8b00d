"""Pyro models of tire forces: priors on friction, likelihood families, decoders.

>>> from models import ModelSpec, build_model, register_decoder
"""

from .decoders import BrushDecoder, HybridDecoder, MagicFormulaDecoder, MLPDecoder
from .likelihoods import GaussianLikelihood, StudentTLikelihood
from .priors import BetaPrior, LabelSigma, MixturePrior, NormalPrior, TruncatedNormalPrior
from .protocols import Decoder, Likelihood, Prior
from .spec import (
    DECODERS,
    LIKELIHOODS,
    PRIORS,
    ModelSpec,
    build_model,
    register_decoder,
    register_likelihood,
    register_prior,
)
from .tire_model import TireModel

__all__ = ["TireModel", "ModelSpec", "build_model", "MLPDecoder", "MagicFormulaDecoder",
           "HybridDecoder", "BrushDecoder", "GaussianLikelihood", "StudentTLikelihood",
           "NormalPrior", "TruncatedNormalPrior", "BetaPrior", "MixturePrior", "LabelSigma",
           "Prior", "Likelihood", "Decoder", "PRIORS", "LIKELIHOODS", "DECODERS", "register_prior",
           "register_likelihood", "register_decoder"]
