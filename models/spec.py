"""Registries of model parts and the spec that names them, for configs, the CLI and runs.

Every prior, likelihood and decoder is registered under a name with its constructor
arguments; a user adds their own with ``@register_prior("name")``,
``@register_likelihood(...)`` or ``@register_decoder(...)``. A :class:`ModelSpec` holds a name
and JSON arguments per part (and, for user parts, the ``module:qualname`` to import on
reload), validates them against the registry, and goes to and from JSON.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from rfe_pyro.nets import ACTIVATIONS, Normalizer, check_hidden
from rfe_pyro.parts import Registry
from rfe_pyro.physics.tir import TireParams

from .decoders import BrushDecoder, HybridDecoder, MagicFormulaDecoder, MLPDecoder
from .likelihoods import GaussianLikelihood, StudentTLikelihood
from .priors import (
    BetaPrior,
    LabelSigma,
    MixturePrior,
    NormalPrior,
    StatePrior,
    TruncatedNormalPrior,
)
from .protocols import Decoder, Likelihood, Prior, check_part
from .tire_model import TireModel

__all__ = ["ModelSpec", "build_model", "PRIORS", "LIKELIHOODS", "DECODERS", "register_prior",
           "register_likelihood", "register_decoder"]

#: priors may declare the fitted normalizer and the network activation (a learned prior);
#: likelihoods take only the user's arguments
PRIORS = Registry("prior", context=("normalizer", "activation"))
LIKELIHOODS = Registry("likelihood")
#: decoders may also declare what the builder knows: the fitted normalizer, the tire file,
#: the observed forces and the network sizes
DECODERS = Registry("decoder", context=("normalizer", "tire", "observe", "hidden", "activation"))

register_prior = PRIORS.register
register_likelihood = LIKELIHOODS.register
register_decoder = DECODERS.register

for _name, _cls in (("normal", NormalPrior), ("truncnormal", TruncatedNormalPrior),
                    ("beta", BetaPrior), ("state", StatePrior), ("mixture", MixturePrior)):
    PRIORS.register(_name, _cls, builtin=True)
LIKELIHOODS.register("gaussian", GaussianLikelihood, builtin=True)
LIKELIHOODS.register("studentt", StudentTLikelihood, builtin=True)
for _name, _cls in (("mlp", MLPDecoder), ("mf", MagicFormulaDecoder),
                    ("hybrid", HybridDecoder), ("brush", BrushDecoder)):
    DECODERS.register(_name, _cls, builtin=True)

_PARTS = {"prior": PRIORS, "likelihood": LIKELIHOODS, "decoder": DECODERS}


@dataclass(frozen=True)
class ModelSpec:
    """Which prior, likelihood and decoder, with their arguments; all JSON-serializable.

    Built-in names: prior ``normal`` | ``truncnormal`` | ``beta`` | ``state`` (learned
    p(mu | state)); likelihood ``gaussian`` |
    ``studentt``; decoder ``mlp`` | ``mf`` | ``hybrid`` | ``brush`` (mf and hybrid need a
    tire file); ``observe``: ("Fx", "Fy") or ("Fx", "Fy", "Mz"). ``*_args`` go to the part's
    constructor, e.g. ``ModelSpec(prior="truncnormal", prior_args={"low": 0.0, "high": 1.2})``.
    ``imports`` is filled in for user parts: their ``module:qualname``.
    """

    prior: str = "normal"
    likelihood: str = "gaussian"
    decoder: str = "mlp"
    observe: tuple[str, ...] = ("Fx", "Fy")
    hidden: tuple[int, ...] = (20, 100)
    activation: str = "tanh"
    label_sigma: LabelSigma = field(default_factory=LabelSigma)
    prior_args: dict[str, Any] = field(default_factory=dict)
    likelihood_args: dict[str, Any] = field(default_factory=dict)
    decoder_args: dict[str, Any] = field(default_factory=dict)
    imports: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        imports = dict(self.imports)
        for kind, reg in _PARTS.items():
            name = getattr(self, kind)
            reg.validate(name, getattr(self, f"{kind}_args"), imports.get(kind))
            path = reg.import_path(name)
            if path is not None:
                imports[kind] = path
        object.__setattr__(self, "imports", imports)
        if tuple(self.observe) not in (("Fx", "Fy"), ("Fx", "Fy", "Mz")):
            raise ValueError(f"observe must be Fx,Fy or Fx,Fy,Mz, got {','.join(self.observe)}")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}")
        check_hidden(tuple(self.hidden), "the model's hidden sizes (--hidden)")
        object.__setattr__(self, "observe", tuple(self.observe))
        object.__setattr__(self, "hidden", tuple(self.hidden))
        for kind in _PARTS:
            object.__setattr__(self, f"{kind}_args", dict(getattr(self, f"{kind}_args")))

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> ModelSpec:
        """Inverse of :meth:`to_dict` (e.g. from config.json); imports user parts first."""
        d = dict(d)
        d["label_sigma"] = LabelSigma(**d.get("label_sigma", {}))
        d["observe"] = tuple(d.get("observe", ("Fx", "Fy")))
        d["hidden"] = tuple(d.get("hidden", (20, 100)))
        return cls(**d)

    def make_prior(self, normalizer: Normalizer | None = None) -> Prior:
        prior = PRIORS.build(self.prior, self.prior_args, self.imports.get("prior"),
                             normalizer=normalizer, activation=self.activation)
        check_part(prior, Prior, "prior", self.prior)
        return prior

    def make_likelihood(self) -> Likelihood:
        lik = LIKELIHOODS.build(self.likelihood, self.likelihood_args,
                                self.imports.get("likelihood"))
        check_part(lik, Likelihood, "likelihood", self.likelihood)
        return lik


def build_model(spec: ModelSpec, normalizer: Normalizer,
                tire: TireParams | None = None) -> TireModel:
    """A :class:`TireModel` from a spec; ``tire`` initializes the mf and hybrid decoders."""
    entry = DECODERS.entry(spec.decoder, spec.imports.get("decoder"))
    tire_param = entry.parameters().get("tire")
    if tire is None and tire_param is not None and tire_param.default is tire_param.empty:
        raise ValueError(f"decoder {spec.decoder!r} needs a tire (.tir) to start from")
    decoder = DECODERS.build(spec.decoder, spec.decoder_args, spec.imports.get("decoder"),
                             normalizer=normalizer, tire=tire, observe=spec.observe,
                             hidden=spec.hidden, activation=spec.activation)
    check_part(decoder, Decoder, "decoder", spec.decoder)
    return TireModel(decoder, spec.make_likelihood(), spec.make_prior(normalizer), normalizer,
                     spec.observe, spec.label_sigma)
