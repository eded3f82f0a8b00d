"""The probabilistic tire model p_theta(F | mu, kappa, alpha, Fz) as a Pyro model."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import pyro
import pyro.distributions as dist
import torch
from pyro.nn import PyroModule
from torch import Tensor, nn

from rfe_pyro.nets import FORCE_COLUMNS, Normalizer

from .priors import LabelSigma, NormalPrior

__all__ = ["TireModel"]

Likelihood = Callable[[Tensor, Tensor], dist.Distribution]


class TireModel(PyroModule):
    """Generative process, for rows i = 1..N in one plate ``"data"``::

        mu_i ~ p(mu | state_i)             (the prior, learned or fixed; for labelled rows
                                            N(mu_GT_i, sigma(state_i)^2) on the prior's support)
        loc_i, scale_i = decoder(mu_i, kappa_i, alpha_i, Fz_i)
        F_i  ~ likelihood(loc_i, scale_i)   F = (Fx, Fy) or (Fx, Fy, Mz), diagonal

    Args:
        decoder: ``nn.Module`` with ``forward(mu, inputs) -> (loc, scale)``.
        likelihood: callable ``(loc, scale) -> Distribution`` with event dim 1.
        prior: object with ``distribution(inputs, mu_label, sigma)`` and ``support``; a
            learned prior (an ``nn.Module``) may add ``label_log_prob(inputs, mu_label)``,
            the labels' fit of its parameters, entered as a ``pyro.factor``.
        normalizer: fitted :class:`~rfe_pyro.nets.Normalizer` (stored with the model).
        observe: which forces F holds, in order.
        label_sigma: sigma(state) of the informative prior.

    ``forward(inputs, obs=None, *, mu_label=None, index=None, num_data=None)``: ``inputs``
    (N, 3) physical [kappa, alpha, Fz]; ``obs`` (N, n_forces) forces or None to sample them;
    ``mu_label`` (N,) ground truth with NaN for unlabelled rows; ``index`` the rows' indices
    in the full data set of size ``num_data`` (minibatch ELBOs are scaled by the plate).
    """

    def __init__(self, decoder: nn.Module, likelihood: Likelihood, prior: object = NormalPrior(),
                 normalizer: Normalizer | None = None, observe: Sequence[str] = ("Fx", "Fy"),
                 label_sigma: LabelSigma = LabelSigma()) -> None:
        super().__init__()
        observe = tuple(observe)
        if observe not in (FORCE_COLUMNS[:2], FORCE_COLUMNS):
            raise ValueError(f"observe must be ('Fx', 'Fy') or ('Fx', 'Fy', 'Mz'), got {observe}")
        self.decoder = decoder
        self.likelihood = likelihood
        self.prior = prior
        self.normalizer = normalizer if normalizer is not None else Normalizer(len(observe))
        self.observe = observe
        self.label_sigma = label_sigma

    def prior_dist(self, inputs: Tensor, mu_label: Tensor | None = None) -> dist.Distribution:
        """The prior of mu for each row (batch shape (N,))."""
        return self.prior.distribution(inputs, mu_label, self.label_sigma)

    def likelihood_dist(self, mu: Tensor, inputs: Tensor) -> dist.Distribution:
        """p(F | mu, state): the one place the observation distribution is built."""
        loc, scale = self.decoder(mu, inputs)
        return self.likelihood(loc, scale)

    def log_joint(self, mu: Tensor, inputs: Tensor, obs: Tensor,
                  mu_label: Tensor | None = None) -> Tensor:
        """log p(F = obs, mu | state) per row: the one log density that NUTS, quadrature, the
        gaps, PSIS and the validation objective use. ``mu`` is (N,) or (S, N) (S values per
        row); the result has its shape. With ``mu_label``, labelled rows use their
        informative prior, as in training."""
        return (self.likelihood_dist(mu, inputs).log_prob(obs)
                + self.prior_dist(inputs, mu_label).log_prob(mu))

    def forward(self, inputs: Tensor, obs: Tensor | None = None, *,
                mu_label: Tensor | None = None, index: Tensor | None = None,
                num_data: int | None = None) -> Tensor:
        n = inputs.shape[0]
        if obs is not None and obs.shape != (n, len(self.observe)):
            raise ValueError(f"obs must have shape ({n}, {len(self.observe)}) for observe="
                             f"{self.observe}, got {tuple(obs.shape)}")
        if index is None:
            index = torch.arange(n)
        # module-local parameters: the networks never enter Pyro's global param store
        with pyro.settings.context(module_local_params=True), pyro.plate(
                "data", num_data or n, subsample=index):
            mu = pyro.sample("mu", self.prior_dist(inputs, mu_label))
            pyro.sample("F", self.likelihood_dist(mu, inputs), obs=obs)
            fit = getattr(self.prior, "label_log_prob", None)
            if fit is not None and mu_label is not None:
                # a learned prior's fit to the labels: constant in mu, so no posterior moves
                pyro.factor("mu_label_fit", fit(inputs, mu_label))
        return mu
