"""Priors on the road friction mu, each with its semi-supervised informative twin.

Every prior builds, in one place (:meth:`distribution`), the prior of a batch of rows: the
population prior for unlabelled rows and N(mu_GT, sigma(state)^2) (restricted to the
prior's support) for labelled rows, so that the latent means friction (paper Sec. III).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass

import pyro.distributions as dist
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from rfe_pyro.data.schema import MU_LOC, MU_SCALE, SLIP_REF
from rfe_pyro.distributions import NormalMixture1D, TruncatedNormal, Where1D, scaled_beta
from rfe_pyro.fields import check_kinds
from rfe_pyro.nets import MLP, Normalizer, reinitialized

__all__ = ["POPULATION_FITS", "FOLD_RATES", "LabelSigma", "NormalPrior",
           "TruncatedNormalPrior", "BetaPrior", "StatePrior", "MixturePrior"]


#: what a StatePrior's population weight is fitted to (``population_fit``): the held-out
#: runs, or every training run out of fold with folds of runs or of maneuvers
POPULATION_FITS = ("held_out", "cross_fit", "cross_fit_maneuvers", "auto")
#: the learning rates a cross-fit's folds are fitted at (``fold_rates``): the run's first
#: rate throughout, or the run's schedule replayed step by step
FOLD_RATES = ("first", "schedule")


@dataclass(frozen=True)
class LabelSigma:
    """sigma(state) of the informative prior: wide at low slip, where the data say little.

    ``sigma = high + (low - high) * exp(-e^2)``, with excitation
    ``e = |(kappa / kappa_ref, alpha / alpha_ref)|``; the references are the paper's
    low-excitation limits. At zero slip sigma = ``low`` (about the population prior's spread,
    so labelled and unlabelled rows ask the same of the amortized guide there).
    """

    high_excitation: float = 0.03
    low_excitation: float = 0.3
    kappa_ref: float = SLIP_REF["kappa"]
    alpha_ref: float = SLIP_REF["alpha"]

    def __post_init__(self) -> None:
        check_kinds(self)  # a value of another kind, NaN or infinity, named first
        if not 0 < self.high_excitation <= self.low_excitation:
            raise ValueError("LabelSigma needs 0 < high_excitation <= low_excitation")
        if self.kappa_ref <= 0 or self.alpha_ref <= 0:
            raise ValueError("LabelSigma references must be > 0")

    def __call__(self, inputs: Tensor) -> Tensor:
        e2 = (inputs[..., 0] / self.kappa_ref) ** 2 + (inputs[..., 1] / self.alpha_ref) ** 2
        return self.high_excitation + (self.low_excitation - self.high_excitation) * torch.exp(-e2)


def _labels(mu_label: Tensor | None, n: int, like: Tensor) -> tuple[Tensor, Tensor]:
    if mu_label is None:
        return torch.zeros(n, dtype=torch.bool), torch.zeros(n, dtype=like.dtype)
    labelled = torch.isfinite(mu_label)
    return labelled, torch.nan_to_num(mu_label, nan=0.5).to(like.dtype)


def _with_labels(base: dist.Distribution, inputs: Tensor, mu_label: Tensor | None,
                 sigma: LabelSigma) -> dist.Distribution:
    """``base`` on unlabelled rows, the informative N(mu_GT, sigma(state)^2) on labelled ones
    (for priors whose base is not a Normal that could carry both)."""
    labelled, mu_gt = _labels(mu_label, inputs.shape[0], inputs)
    if not bool(labelled.any()):
        return base
    return Where1D(labelled, dist.Normal(mu_gt, sigma(inputs)), base)


def _mixed_params(inputs: Tensor, mu_label: Tensor | None, sigma: LabelSigma, loc: float,
                  scale: float) -> tuple[Tensor, Tensor]:
    """Per-row (loc, scale): the population prior's, or (mu_GT, sigma(state)) if labelled."""
    labelled, mu_gt = _labels(mu_label, inputs.shape[0], inputs)
    return (torch.where(labelled, mu_gt, torch.full_like(mu_gt, loc)),
            torch.where(labelled, sigma(inputs), torch.full_like(mu_gt, scale)))


@dataclass(frozen=True)
class NormalPrior:
    """mu ~ Normal(loc, scale) (the paper's choice); default matches friction 0.1..1.0."""

    loc: float = MU_LOC
    scale: float = MU_SCALE
    name = "normal"

    def __post_init__(self) -> None:
        check_kinds(self)  # a value of another kind, NaN or infinity, named first
        if self.scale <= 0:
            raise ValueError("NormalPrior.scale must be > 0")

    @property
    def support(self) -> tuple[float, float]:
        return (-float("inf"), float("inf"))

    @property
    def gaussian_params(self) -> tuple[float, float]:
        """(loc, scale) of the Gaussian kernel: what a label update divides out."""
        return (self.loc, self.scale)

    def distribution(self, inputs: Tensor, mu_label: Tensor | None = None,
                     sigma: LabelSigma = LabelSigma()) -> dist.Distribution:
        loc, scale = _mixed_params(inputs, mu_label, sigma, self.loc, self.scale)
        return dist.Normal(loc, scale)  # one family: TraceMeanField_ELBO's KL stays analytic


@dataclass(frozen=True)
class TruncatedNormalPrior:
    """mu ~ TruncatedNormal(loc, scale; low, high), by default on (0, 1.5)."""

    loc: float = MU_LOC
    scale: float = 0.35
    low: float = 0.0
    high: float = 1.5
    name = "truncnormal"

    @property
    def gaussian_params(self) -> tuple[float, float]:
        """(loc, scale) of the Gaussian kernel: what a label update divides out."""
        return (self.loc, self.scale)

    def __post_init__(self) -> None:
        check_kinds(self)  # a value of another kind, NaN or infinity, named first
        if self.scale <= 0 or not self.low < self.high:
            raise ValueError("TruncatedNormalPrior needs scale > 0 and low < high")

    @property
    def support(self) -> tuple[float, float]:
        return (self.low, self.high)

    def distribution(self, inputs: Tensor, mu_label: Tensor | None = None,
                     sigma: LabelSigma = LabelSigma()) -> dist.Distribution:
        loc, scale = _mixed_params(inputs, mu_label, sigma, self.loc, self.scale)
        return TruncatedNormal(loc, scale, self.low, self.high)


@dataclass(frozen=True)
class BetaPrior:
    """mu = low + (high - low) * Beta(a, b); labelled rows: TruncatedNormal on the interval."""

    a: float = 1.5
    b: float = 1.5
    low: float = 0.0
    high: float = 1.2
    name = "beta"
    #: no Gaussian kernel: a labelled row cannot be updated in closed form
    gaussian_params = None

    def __post_init__(self) -> None:
        check_kinds(self)  # a value of another kind, NaN or infinity, named first
        if self.a <= 0 or self.b <= 0 or not self.low < self.high:
            raise ValueError("BetaPrior needs a, b > 0 and low < high")

    @property
    def support(self) -> tuple[float, float]:
        return (self.low, self.high)

    def distribution(self, inputs: Tensor, mu_label: Tensor | None = None,
                     sigma: LabelSigma = LabelSigma()) -> dist.Distribution:
        n = inputs.shape[0]
        labelled, mu_gt = _labels(mu_label, n, inputs)
        base = scaled_beta(torch.full((n,), self.a, dtype=inputs.dtype),
                           torch.full((n,), self.b, dtype=inputs.dtype), self.low, self.high)
        if not bool(labelled.any()):
            return base
        informative = TruncatedNormal(mu_gt.clamp(self.low, self.high), sigma(inputs),
                                      self.low, self.high)
        return dist.MaskedMixture(labelled, base, informative)


class StatePrior(nn.Module):
    """mu ~ Normal(m(state), s(state)), learned: what the tire state alone says about friction.

    A large load transfer or a large slip at high force needs grip, so the state (kappa,
    alpha, Fz) carries information about mu outside the force likelihood (the deterministic
    baseline uses it). ``m`` and ``s`` come from a small MLP of the normalized state, started
    at the population prior N(MU_LOC, MU_SCALE^2). The parameters are fitted by maximum
    likelihood on the labelled rows' mu_GT (:meth:`label_log_prob`, a ``pyro.factor`` of the
    model: constant in mu, so no posterior changes by it) and by the ELBO's prior term on the
    unlabelled rows. Labelled rows keep the informative prior N(mu_GT, sigma(state)^2).

    ``population_mix``: the unlabelled rows' prior becomes
    ``(1 - w) Normal(m(state), s(state)) + w * population``, with ``w`` fitted by maximum
    likelihood to held-out labels once the tire model is fitted (:meth:`calibrate`, called
    by training before the guide's refit). Fitted on the training runs, p(mu | state) is
    right there and over-confident on new maneuvers (paper-scale continuous data: z-scores'
    sd 0.94 on the training runs, 1.42 and 1.25 on the held-out ones, two seeds); the
    population component carries the runs it does not predict. The guide's closed-form
    label update divides out the Normal, exact while the tire model is fitted (w = 0 until
    then); the guide refitted afterwards is the unlabelled posterior.

    ``population_fit`` says which held-out labels ``w`` is fitted to: "held_out", the
    held-out runs' under this prior (few runs at small scale: 2 of 10, so ``w`` is as good
    as those two runs are typical), or "cross_fit", every training run's under a prior
    fitted without it (:func:`rfe_pyro.inference.prior_fit.cross_fitted_kernel`, folds of
    runs, each fold's prior started afresh by :meth:`restarted`), or
    "cross_fit_maneuvers", the same with one fold per maneuver (the table's ``maneuver``
    column): what a prior says about a maneuver it never saw, as the test's held-out
    maneuvers ask of it; or "auto", the cross-fit of runs where fewer runs are held out than
    it has folds (its estimate of ``w`` rests on more runs, at the cost of folds trained
    without the run's schedule) and the held-out fit from that many on (the trainer
    decides, knowing the split; :func:`rfe_pyro.inference.prior_fit.population_fit_for`).
    ``fold_rates`` says how a cross-fit's folds are fitted: "first", at the run's first
    learning rate throughout (what every measured run did), or "schedule", at the rate the
    run's schedule gave each step (its history's ``lr`` replayed), as the run's own prior
    was fitted; the two differ only where the schedule lowered the rate before the tire
    model's best step (never in the demo's 1,000 steps).
    """

    name = "state"
    #: where the state says nothing: what a filter over many rows starts from and returns to
    population = NormalPrior()

    def __init__(self, normalizer: Normalizer, hidden: Sequence[int] = (32, 32),
                 activation: str = "tanh", min_scale: float = 0.02,
                 population_mix: bool = False, population_fit: str = "held_out",
                 fold_rates: str = "first") -> None:
        super().__init__()
        if not 0 < min_scale < MU_SCALE:
            raise ValueError(f"StatePrior.min_scale must be in (0, {MU_SCALE})")
        if not isinstance(population_mix, bool):
            raise ValueError("StatePrior.population_mix must be true or false, got "
                             f"{population_mix!r}")
        if population_fit not in POPULATION_FITS:
            raise ValueError(f"StatePrior.population_fit must be one of {POPULATION_FITS}, "
                             f"got {population_fit!r}")
        if population_fit != "held_out" and not population_mix:
            raise ValueError("StatePrior.population_fit is how the population weight is "
                             "fitted: it needs population_mix=true")
        if fold_rates not in FOLD_RATES:
            raise ValueError(f"StatePrior.fold_rates must be one of {FOLD_RATES}, got "
                             f"{fold_rates!r}")
        if fold_rates != "first" and population_fit == "held_out":
            raise ValueError("StatePrior.fold_rates is how a cross-fit's folds are fitted: it "
                             "needs population_fit=cross_fit, cross_fit_maneuvers or auto")
        self.normalizer = normalizer
        self.min_scale = float(min_scale)
        self.population_mix = population_mix
        self.population_fit = population_fit
        self.fold_rates = fold_rates
        #: the population component's weight w; 0 until :meth:`calibrate` (saved with the model)
        self.register_buffer("population_weight", torch.zeros(()))
        self.net = MLP(3, tuple(hidden), 2, activation)
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)
        # softplus(raw + shift) = 1 at raw = 0, so the start is the population prior's scale
        self._shift = math.log(math.expm1(1.0))

    @property
    def support(self) -> tuple[float, float]:
        return (-float("inf"), float("inf"))

    def gaussian_kernel(self, inputs: Tensor) -> tuple[Tensor, Tensor]:
        """Per-row (loc, scale) of the unlabelled rows' prior, for a guide's closed-form
        label update. With ``population_mix`` the prior is this Normal until
        :meth:`calibrate` (so the update is exact while the tire model is fitted) and a
        mixture after it, when a labelled row's update is refused rather than approximated."""
        if self._mixing():
            raise ValueError("the StatePrior is mixed with the population prior "
                             f"(w = {float(self.population_weight):.3g}): not Gaussian, so a "
                             "labelled row cannot be updated in closed form; read the "
                             "refitted guide out without labels")
        return self.state_kernel(inputs)

    def _mixing(self) -> bool:
        return self.population_mix and float(self.population_weight) > 0

    def state_kernel(self, inputs: Tensor) -> tuple[Tensor, Tensor]:
        """Per-row (loc, scale) of Normal(m(state), s(state))."""
        out = self.net(self.normalizer.states(inputs))
        loc = MU_LOC + MU_SCALE * out[..., 0]
        scale = self.min_scale + (MU_SCALE - self.min_scale) * F.softplus(out[..., 1]
                                                                          + self._shift)
        return loc, scale

    def label_log_prob(self, inputs: Tensor, mu_label: Tensor) -> Tensor:
        """log p(mu_GT | state) on labelled rows, 0 elsewhere: the labels' fit of the prior."""
        labelled, mu_gt = _labels(mu_label, inputs.shape[0], inputs)
        loc, scale = self.state_kernel(inputs)
        return torch.where(labelled, dist.Normal(loc, scale).log_prob(mu_gt),
                           torch.zeros_like(mu_gt))

    def _mixed(self, loc: Tensor, scale: Tensor) -> NormalMixture1D:
        """(1 - w) Normal(loc, scale) + w * population, per row."""
        w = self.population_weight.to(loc.dtype)
        logits = torch.stack([torch.log1p(-w), torch.log(w)]).expand(loc.shape + (2,))
        pop = self.population
        return NormalMixture1D(logits, torch.stack([loc, torch.full_like(loc, pop.loc)], -1),
                               torch.stack([scale, torch.full_like(scale, pop.scale)], -1))

    @property
    def calibrates(self) -> bool:
        """Whether training must call :meth:`calibrate` on held-out runs (and then refit the
        guide): the optional calibration contract of :class:`models.protocols.Prior`."""
        return self.population_mix

    @property
    def cross_fits(self) -> str | None:
        """What the folds of a cross-fit are ("runs" or "maneuvers") when :meth:`calibrate`
        takes each training row's out-of-fold kernel instead of the held-out runs; None
        when it takes the held-out runs; "auto" when the trainer chooses by the number of
        held-out runs."""
        if not self.population_mix or self.population_fit == "held_out":
            return None
        return {"cross_fit_maneuvers": "maneuvers", "auto": "auto"}.get(self.population_fit,
                                                                        "runs")

    def restarted(self, seed: int) -> StatePrior:
        """A copy of this prior with p(mu | state) started afresh under ``seed`` (hidden
        layers drawn anew, the output at the population prior) and ``w`` = 0: a cross-fit
        fold's start. The global random stream is left as it was."""
        new = copy.deepcopy(self)
        new.population_weight.zero_()
        reinitialized(new.net, seed)
        nn.init.zeros_(new.net[-1].weight)
        nn.init.zeros_(new.net[-1].bias)
        return new

    @torch.no_grad()
    def calibrate(self, inputs: Tensor, mu: Tensor, kernel: tuple[Tensor, Tensor] | None = None,
                  iterations: int = 2000) -> dict:
        """With ``population_mix``, fit ``w`` to held-out rows' labels ``mu`` (NaN:
        unlabelled) by maximum likelihood (EM over the two fixed components; the log
        likelihood is concave in w) and return what it did. ``kernel``: the rows' (loc,
        scale) of p(mu | state) when it is not this prior's own (a cross-fit's out-of-fold
        kernel, one per row of ``inputs``)."""
        if not self.population_mix:
            raise ValueError("StatePrior.calibrate: nothing to calibrate without "
                             "population_mix")
        keep = torch.isfinite(mu)
        if not bool(keep.any()):
            raise ValueError("StatePrior.calibrate needs held-out rows with labels (mu)")
        y = mu[keep].double()
        if kernel is not None and any(t.shape != mu.shape for t in kernel):
            raise ValueError("StatePrior.calibrate: kernel must be (loc, scale) per row of mu")
        rows = (t[keep] for t in kernel) if kernel is not None else self.state_kernel(
            inputs[keep])
        loc, scale = (t.double() for t in rows)
        if kernel is not None and not bool(torch.isfinite(loc).all() and (scale > 0).all()):
            raise ValueError("StatePrior.calibrate: the out-of-fold kernel is not finite on "
                             "every labelled row (a cross-fit fold diverged): lower the "
                             "learning rate")
        la = dist.Normal(loc, scale).log_prob(y)
        lb = dist.Normal(self.population.loc, self.population.scale).log_prob(y)
        w = torch.tensor(0.5, dtype=torch.float64)
        for _ in range(iterations):
            a, b = torch.log1p(-w) + la, torch.log(w) + lb
            new = torch.exp(b - torch.logaddexp(a, b)).mean().clamp(1e-6, 1 - 1e-6)
            done = abs(float(new - w)) < 1e-9
            w = new
            if done:
                break
        self.population_weight.fill_(float(w))
        nll = -self._mixed(loc, scale).log_prob(y).mean()  # the prior it now is
        return {"population_weight": float(self.population_weight), "rows": int(keep.sum()),
                "held_out_nll_state_only": float(-la.mean()), "held_out_nll": float(nll),
                "fit": "held_out" if kernel is None else self._cross_fit_name()}

    def _cross_fit_name(self) -> str:
        """The cross-fit this prior's ``population_fit`` names ("auto" chooses folds of runs)."""
        return "cross_fit" if self.population_fit == "auto" else self.population_fit

    def distribution(self, inputs: Tensor, mu_label: Tensor | None = None,
                     sigma: LabelSigma = LabelSigma()) -> dist.Distribution:
        loc, scale = self.state_kernel(inputs)
        labelled, mu_gt = _labels(mu_label, inputs.shape[0], inputs)
        if not self._mixing():  # before calibrate: the Normal itself
            return dist.Normal(torch.where(labelled, mu_gt, loc),
                               torch.where(labelled, sigma(inputs), scale))
        return _with_labels(self._mixed(loc, scale), inputs, mu_label, sigma)


class MixturePrior(nn.Module):
    """mu ~ sum_k w_k Normal(m_k, s_k), learned: the training labels' friction distribution
    (empirical Bayes), where a fixed Normal puts mass on frictions no road has.

    The weights, locations and scales start as ``components`` equal Normals spread over the
    population prior's central 90 % and are fitted by maximum likelihood on the labelled
    rows' mu_GT (:meth:`label_log_prob`, a ``pyro.factor`` of the model: constant in mu, so
    no posterior changes by it); with ``--cut`` that is all they learn from. Labelled rows
    keep the informative prior N(mu_GT, sigma(state)^2). It has no Gaussian kernel, so a
    guide's closed-form label update is refused (CLI: ``--paper-guide``); the guide refits
    (``--guide-fit exact|simulated``) need none. ``min_scale`` floors the components' sd:
    free components follow the lumps that few training runs' frictions leave (paper-scale
    continuous data, 65 training runs: one seed's 68 % interval covered 63.7 %), components
    no narrower than 0.08 do not (67.0 and 70.0 %); docs/results.md, "study continuous,
    physical decoder and guide fitted on draws".
    """

    name = "mixture"
    #: no Gaussian kernel: a labelled row cannot be updated in closed form
    gaussian_params = None

    def __init__(self, components: int = 5, min_scale: float = 0.02) -> None:
        super().__init__()
        if components < 1:
            raise ValueError("MixturePrior.components must be >= 1")
        if not 0 < min_scale < MU_SCALE:
            raise ValueError(f"MixturePrior.min_scale must be in (0, {MU_SCALE})")
        self.min_scale = float(min_scale)
        k = int(components)
        spread = torch.linspace(-1.645, 1.645, k) if k > 1 else torch.zeros(1)
        self.logits = nn.Parameter(torch.zeros(k))
        self.locs = nn.Parameter(MU_LOC + MU_SCALE * spread)
        # softplus(raw) + min_scale = the population scale over the components' count
        start = max(MU_SCALE / k, 2 * self.min_scale) - self.min_scale
        self.raw_scales = nn.Parameter(torch.full((k,), math.log(math.expm1(start))))

    @property
    def support(self) -> tuple[float, float]:
        return (-float("inf"), float("inf"))

    def mixture(self, n: int, like: Tensor) -> NormalMixture1D:
        """The unlabelled rows' prior, batch shape (n,)."""
        scale = self.min_scale + F.softplus(self.raw_scales)
        k = self.locs.shape[0]
        return NormalMixture1D(self.logits.to(like.dtype).expand(n, k),
                               self.locs.to(like.dtype).expand(n, k),
                               scale.to(like.dtype).expand(n, k))

    def label_log_prob(self, inputs: Tensor, mu_label: Tensor) -> Tensor:
        """log p(mu_GT) on labelled rows, 0 elsewhere: the labels' fit of the prior."""
        labelled, mu_gt = _labels(mu_label, inputs.shape[0], inputs)
        lp = self.mixture(inputs.shape[0], inputs).log_prob(mu_gt)
        return torch.where(labelled, lp, torch.zeros_like(lp))

    def distribution(self, inputs: Tensor, mu_label: Tensor | None = None,
                     sigma: LabelSigma = LabelSigma()) -> dist.Distribution:
        return _with_labels(self.mixture(inputs.shape[0], inputs), inputs, mu_label, sigma)
