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

from rfe_pyro.data.schema import MU_LOC, MU_SCALE

__all__ = ["PerRowIWAE", "PerRowRWS", "ExactPosteriorFit", "SimulatedPosteriorFit",
           "StateEnvelope", "grid_posterior", "prior_span", "trapezoid_widths"]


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


def prior_span(prior, scales: float) -> tuple[float, float]:
    """Where a row's posterior of mu can have mass: the prior's support; for an unbounded
    prior its location +- ``scales`` scales (the population prior's)."""
    lo, hi = prior.support
    if math.isinf(lo) or math.isinf(hi):
        c, s = getattr(prior, "loc", MU_LOC), getattr(prior, "scale", MU_SCALE)
        lo, hi = max(lo, c - scales * s), min(hi, c + scales * s)
    return float(lo), float(hi)


def trapezoid_widths(nodes: Tensor) -> Tensor:
    """The trapezoid rule's width of each of the sorted ``nodes`` (G, N), per row."""
    h = torch.diff(nodes, dim=0)
    return torch.cat([h[:1], h[1:] + h[:-1], h[-1:]]) / 2


def _normalized(nodes: Tensor, lp: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Trapezoid weights (G, N) of the posterior ``exp(lp)`` on sorted ``nodes`` (G, N)
    (normalized per row), with its mean and sd per row."""
    w = torch.softmax(lp + torch.log(trapezoid_widths(nodes)), dim=0)
    mean = (w * nodes).sum(0)
    sd = (w * (nodes - mean) ** 2).sum(0).clamp(min=0).sqrt()
    return w, mean, sd


@torch.no_grad()
def grid_posterior(model, inputs: Tensor, obs: Tensor, coarse: int = 64, fine: int = 32,
                   ) -> tuple[Tensor, Tensor]:
    """The model's exact posterior of mu per row (population prior) on a per-row grid:
    ``(nodes, weights)``, each (fine, N), the weights normalized per row (trapezoid rule).

    Two passes of ``model.log_joint``: a coarse grid over the prior's span finds each row's
    mass, then ``fine`` nodes cover its mean +- 6 sd (at least +- one coarse spacing). The
    trapezoid rule is spectrally accurate for smooth integrands: with the MLP decoder the
    mean and sd agree with the 12,001-node reference quadrature to ~1e-5 sd (tested). A
    likelihood with kinks (the brush model's full sliding, mu clamped at 0.02) costs accuracy:
    up to 0.08 sd in the mean and 18 % in the sd on its worst row of 400 (measured)."""
    lo, hi = prior_span(model.prior, 6.0)
    n = inputs.shape[0]
    grid = torch.linspace(lo, hi, coarse, dtype=inputs.dtype)[:, None].expand(-1, n)
    _, mean, sd = _normalized(grid, model.log_joint(grid, inputs, obs))
    half = torch.maximum(6 * sd, torch.full_like(sd, (hi - lo) / (coarse - 1)))
    a, b = (mean - half).clamp(min=lo), (mean + half).clamp(max=hi)
    t = torch.linspace(0.0, 1.0, fine, dtype=inputs.dtype)[:, None]
    nodes = a + (b - a) * t
    w, _, _ = _normalized(nodes, model.log_joint(nodes, inputs, obs))
    return nodes, w


class ExactPosteriorFit:
    """The guide fitted to its model's exact posterior: the mass-covering
    KL(p_theta(mu | F) || q_phi) per row, up to the posterior's entropy, as
    ``-sum_g w_g log q(mu_g)`` on :func:`grid_posterior` nodes. No sampling noise, and its
    gradient reaches only the guide (the posterior is computed without gradient); the model
    frozen, the targets are computed once (:meth:`targets`)."""

    def __init__(self, coarse: int = 64, fine: int = 32) -> None:
        if coarse < 8 or fine < 8:
            raise ValueError("coarse and fine must be >= 8 nodes")
        self.coarse, self.fine = int(coarse), int(fine)

    def targets(self, model, inputs: Tensor, obs: Tensor, chunk: int = 4096,
                ) -> tuple[Tensor, Tensor]:
        """``(nodes, weights)`` (fine, N) of every row's exact posterior, in chunks."""
        parts = [grid_posterior(model, inputs[i: i + chunk], obs[i: i + chunk], self.coarse,
                                self.fine) for i in range(0, inputs.shape[0], chunk)]
        return torch.cat([a for a, _ in parts], 1), torch.cat([b for _, b in parts], 1)

    @staticmethod
    def cross_entropy(guide, inputs: Tensor, obs: Tensor, nodes: Tensor, weights: Tensor,
                      index: Tensor | None = None) -> Tensor:
        """Mean over the rows of -E_p[log q(mu | F)] (nats per row) for given targets."""
        log_q = guide.posterior(inputs, obs, index=index).log_prob(nodes)
        # a bounded family gives -inf outside its support: where p has no mass, no loss
        log_q = torch.where(weights > 0, log_q, torch.zeros_like(log_q))
        return -(weights * log_q).sum(0).mean()


class SimulatedPosteriorFit:
    """The guide fitted on draws from its frozen model: at each training row's state, mu from
    the model's population prior and F from its likelihood, then ``-log q(mu | F, state)``.
    Its expectation is E_state E_F KL(p_theta(mu | F) || q) plus a constant, so the model's
    exact posterior is its minimum, as for :class:`ExactPosteriorFit`; but every step draws
    fresh forces over every friction at every recorded state, where the recorded rows tie
    each state to its run's friction. Fitted to those rows' exact posteriors, a guide learns
    the training runs' region of (F, state) and misses the held-out runs' (exploratory
    refits on the hybrid decoder: training cross-entropy -0.58 and falling while the
    held-out runs' rose from -0.49 to -0.43). On draws the guide's test log loss came within
    0.033 nats of its model's exact posterior's, against 0.135 for the fit to the recorded
    rows (docs/results.md, "gap split, physical decoder"). The sleep phase of wake-sleep
    (Hinton et al. 1995), or neural posterior estimation (Papamakarios & Murray 2016) on the
    learned model; one decoder pass per row and step, no quadrature."""

    @staticmethod
    def loss(model, guide, inputs: Tensor, reverse_kl: float = 0.0) -> Tensor:
        """Mean ``-log q(mu | F, state)`` (nats per row) over one draw per row of ``inputs``;
        with ``reverse_kl`` > 0 plus that weight times the mode-seeking
        ``E_q[log q(mu' | F) - log p(F, mu' | state)]`` (KL(q || p_theta(mu | F)) up to
        ``log p(F)``, one reparameterized draw mu' ~ q per row, the model's one
        ``log_joint``) at the same forces. The two KLs share their minimum, the exact
        posterior; a guide short of it trades differently: the mass-covering KL barely
        charges q for mass where p has none, which the mode-seeking one charges by
        ``-log p``. The model's parameters get no gradient either way (freeze them)."""
        with torch.no_grad():
            mu = model.prior_dist(inputs).sample()
            obs = model.likelihood_dist(mu, inputs).sample()
        q = guide.posterior(inputs, obs)
        loss = -q.log_prob(mu).mean()
        if reverse_kl > 0:
            loss = loss + reverse_kl * SimulatedPosteriorFit.mode_seeking(
                model, q, inputs, obs).mean()
        return loss

    @staticmethod
    def mode_seeking(model, q, inputs: Tensor, obs: Tensor, draws: int = 1) -> Tensor:
        """Per row, ``log q(mu') - log p(F = obs, mu' | state)`` averaged over ``draws``
        reparameterized draws mu' ~ q: an unbiased estimate of KL(q || p_theta(mu | F))
        - log p_theta(F), the negative ELBO of the frozen model, differentiable in q."""
        draw = q.rsample((draws,))
        return (q.log_prob(draw) - model.log_joint(draw, inputs, obs)).mean(0)

    @staticmethod
    def recombined(inputs: Tensor, share: float = 0.5, mirror: bool = False) -> Tensor:
        """``inputs`` with the last ``share`` of its rows replaced by states recombined from
        the batch's columns, each drawn from another row (the product of the columns'
        marginals: combined slip where the rows had pure slip, loads at other slips).
        The minimum of the fit is the model's exact posterior at whatever states it is
        drawn at, so this moves only where the guide's capacity goes: onto states that
        maneuvers outside the training runs reach (measured at small scale, physical
        decoder: the model's exact posterior 0.24 nats from the oracle on the test rows, the
        guide refitted at the rows' states 5.8). With ``mirror`` the recombined slips
        (columns 0 and 1: kappa, alpha) also take a random sign each, the columns'
        marginals made symmetric: braking where the runs drove, left turns where they
        turned right (measured at small scale, seed 2: the training rows' alpha spans
        -0.05 to 0.19 rad at its 0.5 and 99.5 % quantiles, the test rows' -0.35 to 0.37)."""
        def draw(n: int) -> Tensor:
            cols = [inputs[torch.randint(len(inputs), (n,)), j] for j in range(inputs.shape[1])]
            if mirror:
                for j in (0, 1):
                    cols[j] = cols[j] * (2 * torch.randint(2, (n,), dtype=cols[j].dtype) - 1)
            return torch.stack(cols, 1)

        return _with_tail(inputs, share, draw)


class StateEnvelope:
    """States drawn evenly over the rows' envelope, for a simulated refit: each
    slip uniform in ``asinh(x / s)`` (``s`` its median magnitude, the scale the networks
    see) between minus and plus its largest magnitude, so that every decade of slip, both
    signs and every combination of the two slips are drawn alike; the load uniform over
    its range. The rows themselves are mostly near zero slip, and their maneuvers tie large
    longitudinal to small lateral slip and back; test maneuvers (braking in a turn) reach
    both at once (measured at small scale, seed 2: 23 % of the test rows at combined slip
    against 2 % of the training rows, and 77 % of the guide's gap to its model there).

    ``held_out``: more states (the held-out runs') whose extremes widen the envelope; the
    scales stay the rows'. A refit validated on held-out runs gets their states' extent:
    measured at small scale, seed 2, the one run at large slip angle (up to 0.46 rad) was
    held out, the rows' envelope stopped at 0.04 rad, and the guide missed its model's
    posterior at the test maneuvers' slip angles (test coverage 62 / 84 / 89 % where the
    model's exact posterior covered 74 / 96 / 99 %)."""

    def __init__(self, inputs: Tensor, held_out: Tensor | None = None) -> None:
        slips = inputs[:, :2].abs()
        self.scale = slips.median(0).values.clamp(min=1e-5)
        every = inputs if held_out is None else torch.cat([inputs, held_out.to(inputs.dtype)])
        self.t_max = torch.asinh(every[:, :2].abs().max(0).values / self.scale)
        self.fz = (float(every[:, 2].min()), float(every[:, 2].max()))

    def sample(self, n: int) -> Tensor:
        """``n`` states (n, 3): kappa, alpha, Fz."""
        t = (2 * torch.rand(n, 2) - 1) * self.t_max
        fz = self.fz[0] + (self.fz[1] - self.fz[0]) * torch.rand(n, 1)
        return torch.cat([self.scale * torch.sinh(t), fz], 1)

    def draw(self, n: int) -> Tensor:
        """``n`` states for a batch's envelope share: evenly (a subclass may draw otherwise)."""
        return self.sample(n)

    def replace(self, inputs: Tensor, share: float = 0.5) -> Tensor:
        """``inputs`` with the last ``share`` of its rows replaced by :meth:`draw`'s."""
        return _with_tail(inputs, share, lambda n: self.draw(n).to(inputs.dtype))


def _with_tail(inputs: Tensor, share: float, draw) -> Tensor:
    """``inputs`` with its last ``share`` of rows replaced by ``draw(n)`` (n, columns)."""
    n = int(round(share * len(inputs)))
    return inputs if n == 0 else torch.cat([inputs[: len(inputs) - n], draw(n)])
