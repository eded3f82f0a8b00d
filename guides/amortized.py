"""Amortized friction estimators q_phi(mu | F, kappa, alpha, Fz) as Pyro guides."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import pyro
import pyro.distributions as dist
import torch
import torch.nn.functional as F
from pyro.nn import PyroModule
from torch import Tensor

from rfe_pyro.data.schema import MU_LOC, MU_SCALE
from rfe_pyro.distributions import NormalMixture1D, SplineNormal, TruncatedNormal, Where1D
from rfe_pyro.nets import MLP, Normalizer

__all__ = ["AmortizedNormalGuide", "AmortizedBoundedGuide", "AmortizedMixtureGuide",
           "AmortizedFlowGuide", "LabelUpdate"]

_MU_LOC, _MU_SCALE = MU_LOC, MU_SCALE


@dataclass(frozen=True)
class LabelUpdate:
    """How a labelled row's guide folds in its informative prior, in closed form.

    The encoder approximates the posterior under the population prior N(loc, scale^2),
    q(mu | F) ~ p(F | mu) N(mu; loc, scale^2). A labelled row's exact posterior is
    p(F | mu) N(mu; mu_GT, sigma^2), i.e. q(mu | F) N(mu; mu_GT, sigma^2) / N(mu; loc, scale^2):
    Gaussian again (on the same support for truncated families). Using that as the guide of
    labelled rows makes every row train the encoder towards the same, unlabelled target, so
    that the estimator is calibrated where no labels exist. ``sigma`` is the model's
    sigma(state) callable. A prior whose kernel depends on the state (a learned p(mu | state))
    gives ``kernel(inputs) -> (loc, scale)`` per row; it is detached here, so the prior is
    fitted by the model's terms alone, not bent to shape the labelled rows' guide.
    """

    loc: float
    scale: float
    sigma: Callable[[Tensor], Tensor]
    kernel: Callable[[Tensor], tuple[Tensor, Tensor]] | None = None

    def prior_kernel(self, inputs: Tensor) -> tuple[Tensor | float, Tensor | float]:
        """(loc, scale) of the unlabelled rows' prior that the encoder's q includes."""
        if self.kernel is None:
            return self.loc, self.scale
        loc, scale = self.kernel(inputs)
        return loc.detach(), scale.detach()

    def __call__(self, m: Tensor, s: Tensor, inputs: Tensor, mu_label: Tensor,
                 ) -> tuple[Tensor, Tensor]:
        labelled = torch.isfinite(mu_label)
        y = torch.nan_to_num(mu_label, nan=self.loc)
        sig2 = self.sigma(inputs) ** 2
        p_loc, p_scale = self.prior_kernel(inputs)
        # precision and natural mean the encoder's q implies for the force likelihood alone
        lam = 1 / s**2 - 1 / p_scale**2
        implied = lam > 0
        lam = torch.where(implied, lam, torch.zeros_like(lam))
        eta = torch.where(implied, m / s**2 - p_loc / p_scale**2, torch.zeros_like(m))
        prec = lam + 1 / sig2
        loc = (eta + y / sig2) / prec
        return torch.where(labelled, loc, m), torch.where(labelled, prec.rsqrt(), s)


class _Encoder(PyroModule):
    """Shared machinery: features of (state, forces) -> MLP -> ``n_out`` raw outputs per row
    -> q. Subclasses say how outputs become q (:meth:`family`) and how a labelled row's q is
    formed (:meth:`labelled`)."""

    n_out = 2

    def __init__(self, normalizer: Normalizer, hidden: Sequence[int] = (20, 100),
                 activation: str = "tanh", label_update: LabelUpdate | None = None) -> None:
        super().__init__()
        self.normalizer = normalizer
        self.net = MLP(3 + normalizer.n_forces, hidden, self.n_out, activation)
        self.label_update = label_update

    def raw(self, inputs: Tensor, obs: Tensor) -> Tensor:
        return self.net(self.normalizer.encoder_features(inputs, obs))

    def family(self, out: Tensor) -> dist.Distribution:
        """q of each row from the net's raw outputs ``out`` (N, n_out)."""
        raise NotImplementedError

    def labelled(self, out: Tensor, q: dist.Distribution, inputs: Tensor, mu_label: Tensor,
                 ) -> dist.Distribution:
        """Labelled rows' guide: q's Gaussian moment match folded with the informative prior
        by :class:`LabelUpdate` (a Normal; that prior, sd 0.03 at high excitation, dominates
        the product), the family's own q on unlabelled rows."""
        loc, scale = self.label_update(q.mean, q.stddev, inputs, mu_label)
        return Where1D(torch.isfinite(mu_label), dist.Normal(loc, scale), q)

    def posterior(self, inputs: Tensor, obs: Tensor, *, index: Tensor | None = None,
                  mu_label: Tensor | None = None) -> dist.Distribution:
        """q(mu | F, state) of each row (``index`` unused: amortized). With ``mu_label`` and a
        :class:`LabelUpdate`, labelled rows fold in their informative prior."""
        out = self.raw(inputs, obs)
        q = self.family(out)
        if mu_label is not None and self.label_update is not None:
            return self.labelled(out, q, inputs, mu_label)
        return q

    def forward(self, inputs: Tensor, obs: Tensor | None = None, *,
                mu_label: Tensor | None = None, index: Tensor | None = None,
                num_data: int | None = None) -> Tensor:
        if obs is None:
            raise ValueError("an amortized guide needs the observed forces obs")
        n = inputs.shape[0]
        if index is None:
            index = torch.arange(n)
        with pyro.settings.context(module_local_params=True), pyro.plate(
                "data", num_data or n, subsample=index):
            return pyro.sample("mu", self.posterior(inputs, obs, mu_label=mu_label))


class _GaussianEncoder(_Encoder):
    """q is a (truncated) Normal(loc, scale): the label update acts on (loc, scale) exactly."""

    def params(self, out: Tensor) -> tuple[Tensor, Tensor]:
        """Location and scale of q (before truncation, for bounded guides)."""
        raise NotImplementedError

    def gaussian(self, loc: Tensor, scale: Tensor) -> dist.Distribution:
        raise NotImplementedError

    def family(self, out: Tensor) -> dist.Distribution:
        return self.gaussian(*self.params(out))

    def labelled(self, out: Tensor, q: dist.Distribution, inputs: Tensor, mu_label: Tensor,
                 ) -> dist.Distribution:
        return self.gaussian(*self.label_update(*self.params(out), inputs, mu_label))


class AmortizedNormalGuide(_GaussianEncoder):
    """q(mu | F, state) = Normal(loc, scale) from an MLP (paper: hidden 20, 100; eq. 5).

    ``forward(inputs, obs, *, mu_label=None, index=None, num_data=None)`` as the model's;
    ``posterior(inputs, obs)`` builds q, the one place it is built.
    """

    def params(self, out: Tensor) -> tuple[Tensor, Tensor]:
        return _MU_LOC + _MU_SCALE * out[..., 0], _MU_SCALE * F.softplus(out[..., 1]) + 1e-4

    def gaussian(self, loc: Tensor, scale: Tensor) -> dist.Distribution:
        return dist.Normal(loc, scale)


class AmortizedBoundedGuide(_GaussianEncoder):
    """q(mu | F, state) = TruncatedNormal on the prior's support (low, high)."""

    def __init__(self, normalizer: Normalizer, low: float = 0.0, high: float = 1.5,
                 hidden: Sequence[int] = (20, 100), activation: str = "tanh",
                 label_update: LabelUpdate | None = None) -> None:
        if not low < high:
            raise ValueError("AmortizedBoundedGuide needs low < high")
        super().__init__(normalizer, hidden, activation, label_update)
        self.low, self.high = float(low), float(high)

    def params(self, out: Tensor) -> tuple[Tensor, Tensor]:
        width = self.high - self.low
        # location kept inside the support, so the truncation never sits in a far tail
        loc = self.low + width * torch.sigmoid(out[..., 0] + torch.logit(torch.tensor(
            (_MU_LOC - self.low) / width).clamp(0.01, 0.99)))
        return loc, _MU_SCALE * F.softplus(out[..., 1]) + 1e-4

    def gaussian(self, loc: Tensor, scale: Tensor) -> dist.Distribution:
        loc = loc.clamp(self.low, self.high)  # a label update may step outside
        return TruncatedNormal(loc, scale, self.low, self.high)


class AmortizedMixtureGuide(_Encoder):
    """q(mu | F, state) = a mixture of ``components`` Normals from an MLP: room for the
    two-mode posteriors of low excitation (where a force fits a low and a high friction) and
    for skewed ones. Component locations start spread over the friction range."""

    def __init__(self, normalizer: Normalizer, components: int = 3,
                 hidden: Sequence[int] = (20, 100), activation: str = "tanh",
                 label_update: LabelUpdate | None = None) -> None:
        if components < 1:
            raise ValueError("AmortizedMixtureGuide needs components >= 1")
        self.components = int(components)
        self.n_out = 3 * self.components
        super().__init__(normalizer, hidden, activation, label_update)
        self.register_buffer("offsets", torch.linspace(-1.0, 1.0, self.components)
                             if self.components > 1 else torch.zeros(1))

    def family(self, out: Tensor) -> dist.Distribution:
        k = self.components
        logits, a, b = out[..., :k], out[..., k:2 * k], out[..., 2 * k:]
        return NormalMixture1D(logits, _MU_LOC + _MU_SCALE * (a + self.offsets),
                               _MU_SCALE * F.softplus(b) + 1e-4)


#: raw derivative offset so that a zero output gives a slope of 1 (softplus(0.5413) = 1)
_UNIT_SLOPE = math.log(math.e - 1)


class AmortizedFlowGuide(_Encoder):
    """q(mu | F, state): a conditional normalizing flow, ``mu = loc + scale * g(z)``,
    ``z ~ N(0, 1)``, with ``g`` a monotone rational(-linear) spline of ``bins`` bins on
    [-bound, bound] whose knots the MLP outputs per row (Pyro's spline; Durkan et al. 2019).
    A zero output is the identity, so training starts from the Gaussian guide."""

    def __init__(self, normalizer: Normalizer, bins: int = 8, bound: float = 3.0,
                 hidden: Sequence[int] = (20, 100), activation: str = "tanh",
                 label_update: LabelUpdate | None = None) -> None:
        if bins < 2 or bound <= 0:
            raise ValueError("AmortizedFlowGuide needs bins >= 2 and bound > 0")
        self.bins, self.bound = int(bins), float(bound)
        self.n_out = 2 + 4 * self.bins - 1
        super().__init__(normalizer, hidden, activation, label_update)

    def family(self, out: Tensor) -> dist.Distribution:
        k = self.bins
        loc = _MU_LOC + _MU_SCALE * out[..., 0]
        scale = _MU_SCALE * F.softplus(out[..., 1]) + 1e-4
        w = torch.softmax(out[..., 2:2 + k], -1)
        h = torch.softmax(out[..., 2 + k:2 + 2 * k], -1)
        d = F.softplus(out[..., 2 + 2 * k:1 + 3 * k] + _UNIT_SLOPE)  # Pyro adds a 1e-3 floor
        lam = torch.sigmoid(out[..., 1 + 3 * k:])
        return SplineNormal(loc, scale, w, h, d, lam, self.bound)
