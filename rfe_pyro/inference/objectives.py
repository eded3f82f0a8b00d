"""Multi-particle objectives per row, on the model's one log density and the guide's one
``posterior``: the importance-weighted bound and reweighted wake-sleep.

Pyro's ``RenyiELBO`` has no ``differentiable_loss`` (it calls backward itself), which our
training loop needs to add the labelled term. Pyro's ``ReweightedWakeSleep`` weighs the
particles of the whole minibatch jointly (it sums log densities over the plate before it
normalizes the weights), which for one local latent per row degenerates: with 1,024 rows a
single particle takes all the weight.
Our rows are conditionally independent, so each row gets its own weights.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["PerRowIWAE", "PerRowRWS"]


def _scale(inputs: Tensor, num_data: int | None) -> float:
    n = inputs.shape[0]
    return (num_data or n) / n  # a minibatch stands for num_data rows, as the plate scales


class PerRowIWAE:
    """The importance-weighted bound (Burda et al. 2016; RenyiELBO with alpha = 0) per row:
    ``-sum_rows log (1/K) sum_k p(F, mu_k) / q(mu_k)`` with reparameterized draws."""

    def __init__(self, num_particles: int = 8) -> None:
        if num_particles < 1:
            raise ValueError("num_particles must be >= 1")
        self.num_particles = int(num_particles)

    def differentiable_loss(self, model, guide, inputs: Tensor, obs: Tensor, *,
                            mu_label: Tensor | None = None, index: Tensor | None = None,
                            num_data: int | None = None) -> Tensor:
        q = guide.posterior(inputs, obs, index=index, mu_label=mu_label)
        mu = q.rsample((self.num_particles,))
        log_w = model.log_joint(mu, inputs, obs, mu_label) - q.log_prob(mu)
        bound = log_w.logsumexp(0) - math.log(self.num_particles)
        return -_scale(inputs, num_data) * bound.sum()


class PerRowRWS:
    """Reweighted wake-sleep (Bornschein & Bengio 2015; Le et al. 2019), per row.

    With K draws mu_k ~ q(mu | F) (no gradient through the draws) and log weights
    ``w_k = log p(F, mu_k) - log q(mu_k)``:

    * wake-theta (the model): ``-log (1/K) sum_k exp(w_k)``, the importance-weighted bound;
    * wake-phi (the guide): ``-sum_k softmax(w)_k log q(mu_k)``, a self-normalized estimate
      of the mass-covering KL(p(mu | F) || q), whose gradient reaches only the guide.

    ``differentiable_loss`` has the ELBOs' signature; its value is the sum of both (minus the
    bound plus the guide's cross-entropy), scaled to ``num_data`` rows like the plate's.
    """

    def __init__(self, num_particles: int = 8) -> None:
        if num_particles < 2:
            raise ValueError("reweighted wake-sleep needs num_particles >= 2 (with one "
                             "particle its guide gradient is zero in expectation)")
        self.num_particles = int(num_particles)

    def differentiable_loss(self, model, guide, inputs: Tensor, obs: Tensor, *,
                            mu_label: Tensor | None = None, index: Tensor | None = None,
                            num_data: int | None = None) -> Tensor:
        q = guide.posterior(inputs, obs, index=index, mu_label=mu_label)
        with torch.no_grad():
            mu = q.sample((self.num_particles,))
        log_q = q.log_prob(mu)
        log_w = model.log_joint(mu, inputs, obs, mu_label) - log_q.detach()
        wake_theta = -(log_w.logsumexp(0) - math.log(self.num_particles))
        wake_phi = -(torch.softmax(log_w.detach(), 0) * log_q).sum(0)
        return _scale(inputs, num_data) * (wake_theta + wake_phi).sum()
