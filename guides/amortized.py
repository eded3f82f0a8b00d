"""Amortized friction estimators q_phi(mu | F, kappa, alpha, Fz) as Pyro guides."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import pyro
import pyro.distributions as dist
import torch
import torch.nn.functional as F
from pyro.nn import PyroModule
from torch import Tensor

from rfe_pyro.data.schema import MU_LOC, MU_SCALE
from rfe_pyro.distributions import TruncatedNormal
from rfe_pyro.nets import MLP, Normalizer

__all__ = ["AmortizedNormalGuide", "AmortizedBoundedGuide", "LabelUpdate"]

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
    sigma(state) callable.
    """

    loc: float
    scale: float
    sigma: Callable[[Tensor], Tensor]

    def __call__(self, m: Tensor, s: Tensor, inputs: Tensor, mu_label: Tensor,
                 ) -> tuple[Tensor, Tensor]:
        labelled = torch.isfinite(mu_label)
        y = torch.nan_to_num(mu_label, nan=self.loc)
        sig2 = self.sigma(inputs) ** 2
        # precision and natural mean the encoder's q implies for the force likelihood alone
        lam = 1 / s**2 - 1 / self.scale**2
        implied = lam > 0
        lam = torch.where(implied, lam, torch.zeros_like(lam))
        eta = torch.where(implied, m / s**2 - self.loc / self.scale**2, torch.zeros_like(m))
        prec = lam + 1 / sig2
        loc = (eta + y / sig2) / prec
        return torch.where(labelled, loc, m), torch.where(labelled, prec.rsqrt(), s)


class _Encoder(PyroModule):
    """Shared machinery: features of (state, forces) -> MLP -> two raw outputs per row."""

    def __init__(self, normalizer: Normalizer, hidden: Sequence[int] = (20, 100),
                 activation: str = "tanh", label_update: LabelUpdate | None = None) -> None:
        super().__init__()
        self.normalizer = normalizer
        self.net = MLP(3 + normalizer.n_forces, hidden, 2, activation)
        self.label_update = label_update

    def raw(self, inputs: Tensor, obs: Tensor) -> tuple[Tensor, Tensor]:
        out = self.net(self.normalizer.encoder_features(inputs, obs))
        return out[..., 0], out[..., 1]

    def params(self, inputs: Tensor, obs: Tensor) -> tuple[Tensor, Tensor]:
        """Location and scale of q (before truncation, for bounded guides)."""
        raise NotImplementedError

    def family(self, loc: Tensor, scale: Tensor) -> dist.Distribution:
        raise NotImplementedError

    def posterior(self, inputs: Tensor, obs: Tensor, *, index: Tensor | None = None,
                  mu_label: Tensor | None = None) -> dist.Distribution:
        """q(mu | F, state) of each row (``index`` unused: amortized). With ``mu_label`` and a
        :class:`LabelUpdate`, labelled rows fold in their informative prior."""
        loc, scale = self.params(inputs, obs)
        if mu_label is not None and self.label_update is not None:
            loc, scale = self.label_update(loc, scale, inputs, mu_label)
        return self.family(loc, scale)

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


class AmortizedNormalGuide(_Encoder):
    """q(mu | F, state) = Normal(loc, scale) from an MLP (paper: hidden 20, 100; eq. 5).

    ``forward(inputs, obs, *, mu_label=None, index=None, num_data=None)`` as the model's;
    ``posterior(inputs, obs)`` builds q, the one place it is built.
    """

    def params(self, inputs: Tensor, obs: Tensor) -> tuple[Tensor, Tensor]:
        a, b = self.raw(inputs, obs)
        return _MU_LOC + _MU_SCALE * a, _MU_SCALE * F.softplus(b) + 1e-4

    def family(self, loc: Tensor, scale: Tensor) -> dist.Distribution:
        return dist.Normal(loc, scale)


class AmortizedBoundedGuide(_Encoder):
    """q(mu | F, state) = TruncatedNormal on the prior's support (low, high)."""

    def __init__(self, normalizer: Normalizer, low: float = 0.0, high: float = 1.5,
                 hidden: Sequence[int] = (20, 100), activation: str = "tanh",
                 label_update: LabelUpdate | None = None) -> None:
        if not low < high:
            raise ValueError("AmortizedBoundedGuide needs low < high")
        super().__init__(normalizer, hidden, activation, label_update)
        self.low, self.high = float(low), float(high)

    def params(self, inputs: Tensor, obs: Tensor) -> tuple[Tensor, Tensor]:
        a, b = self.raw(inputs, obs)
        width = self.high - self.low
        # location kept inside the support, so the truncation never sits in a far tail
        loc = self.low + width * torch.sigmoid(a + torch.logit(torch.tensor(
            (_MU_LOC - self.low) / width).clamp(0.01, 0.99)))
        return loc, _MU_SCALE * F.softplus(b) + 1e-4

    def family(self, loc: Tensor, scale: Tensor) -> dist.Distribution:
        loc = loc.clamp(self.low, self.high)  # a label update may step outside
        return TruncatedNormal(loc, scale, self.low, self.high)
