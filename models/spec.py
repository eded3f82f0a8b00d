"""Named model parts and a builder, for configs, the CLI and saved runs."""

from __future__ import annotations

from dataclasses import dataclass, field

from rfe_pyro.nets import ACTIVATIONS, Normalizer
from rfe_pyro.physics.tir import TireParams

from .decoders import DECODERS, HybridDecoder, MagicFormulaDecoder, MLPDecoder
from .likelihoods import LIKELIHOODS, GaussianLikelihood, StudentTLikelihood
from .priors import PRIORS, BetaPrior, LabelSigma, NormalPrior, TruncatedNormalPrior
from .tire_model import TireModel

__all__ = ["ModelSpec", "build_model"]


@dataclass(frozen=True)
class ModelSpec:
    """Which prior, likelihood and decoder; all JSON-serializable.

    ``prior``: normal | truncnormal | beta; ``likelihood``: gaussian | studentt;
    ``decoder``: mlp | mf | hybrid (mf and hybrid need a tire file);
    ``observe``: ("Fx", "Fy") or ("Fx", "Fy", "Mz").
    """

    prior: str = "normal"
    likelihood: str = "gaussian"
    decoder: str = "mlp"
    observe: tuple[str, ...] = ("Fx", "Fy")
    hidden: tuple[int, ...] = (20, 100)
    activation: str = "tanh"
    student_df: float = 4.0
    label_sigma: LabelSigma = field(default_factory=LabelSigma)

    def __post_init__(self) -> None:
        if self.prior not in PRIORS:
            raise ValueError(f"prior must be one of {sorted(PRIORS)}, got {self.prior!r}")
        if self.likelihood not in LIKELIHOODS:
            raise ValueError(f"likelihood must be one of {sorted(LIKELIHOODS)}, got "
                             f"{self.likelihood!r}")
        if self.decoder not in DECODERS:
            raise ValueError(f"decoder must be one of {list(DECODERS)}, got {self.decoder!r}")
        if tuple(self.observe) not in (("Fx", "Fy"), ("Fx", "Fy", "Mz")):
            raise ValueError(f"observe must be Fx,Fy or Fx,Fy,Mz, got {','.join(self.observe)}")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}")
        if not self.hidden or any(h < 1 for h in self.hidden):
            raise ValueError("hidden sizes must be >= 1")
        object.__setattr__(self, "observe", tuple(self.observe))
        object.__setattr__(self, "hidden", tuple(self.hidden))

    @classmethod
    def from_dict(cls, d: dict) -> ModelSpec:
        """Inverse of ``dataclasses.asdict`` (e.g. from config.json)."""
        d = dict(d)
        d["label_sigma"] = LabelSigma(**d.get("label_sigma", {}))
        d["observe"] = tuple(d.get("observe", ("Fx", "Fy")))
        d["hidden"] = tuple(d.get("hidden", (20, 100)))
        return cls(**d)

    def make_prior(self) -> NormalPrior | TruncatedNormalPrior | BetaPrior:
        return PRIORS[self.prior]()

    def make_likelihood(self) -> GaussianLikelihood | StudentTLikelihood:
        if self.likelihood == "studentt":
            return StudentTLikelihood(self.student_df)
        return GaussianLikelihood()


def build_model(spec: ModelSpec, normalizer: Normalizer,
                tire: TireParams | None = None) -> TireModel:
    """A :class:`TireModel` from a spec; ``tire`` initializes the mf and hybrid decoders."""
    if spec.decoder in ("mf", "hybrid") and tire is None:
        raise ValueError(f"decoder {spec.decoder!r} needs a tire (.tir) to start from")
    if spec.decoder == "mlp":
        decoder = MLPDecoder(normalizer, spec.hidden, spec.activation)
    elif spec.decoder == "mf":
        decoder = MagicFormulaDecoder(tire, spec.observe)
    else:
        decoder = HybridDecoder(tire, normalizer, spec.observe, spec.hidden, spec.activation)
    return TireModel(decoder, spec.make_likelihood(), spec.make_prior(), normalizer,
                     spec.observe, spec.label_sigma)
