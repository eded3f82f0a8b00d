"""Does the amortized guide carry beyond the training rows' states? A check without test rows.

A refitted guide is validated on held-out runs of the training maneuvers, so its held-out
objective sees only the states those maneuvers reach. Test maneuvers reach others (braking
in a turn: large slip angle and high utilization at once), where the guide has seen only
draws over the rows' envelope of states (:class:`~rfe_pyro.inference.objectives.StateEnvelope`).
This check draws fixed (mu, F) from the frozen model at states spread over that envelope
and at the training rows' own states, and measures the mass-covering KL(p_theta(mu | F) ||
q(mu | F)) per draw against the model's exact posterior by quadrature
(:func:`~rfe_pyro.inference.objectives.grid_posterior`): no test row is used, and the
result says where the guide is not yet its model's posterior.

The envelope spans the held-out runs' states too (their extremes), as the refit's draws do.
Measured at small scale, seed 2, before the refit's envelope reached them (its one run at a
large slip angle was held out): the guide's KL over this envelope 2.3 nats per draw (34 % of
draws over 1 nat) against 0.14 at the training rows' states, its test coverage 62 / 84 / 89 %
where its own model's exact posterior covered 74 / 96 / 99 %; refitted over it, 0.16 nats
and 69.0 / 95.5 / 98.8 % (docs/results.md, "demo seeds, the envelope to the held-out runs":
0.14-0.20 nats on the six demo seeds). At paper scale 0.03-0.04 nats on the four study runs.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import Tensor

from rfe_pyro.inference.objectives import StateEnvelope, grid_posterior, trapezoid_widths

__all__ = ["EnvelopeCheck", "run_envelope_check", "check_envelope", "mass_covering_kl",
           "simulated_kl", "AdaptiveEnvelope", "ENVELOPE_DRAWS", "ENVELOPE_SEED",
           "ENVELOPE_KL_LIMIT"]

#: draws at the envelope's states and as many at the training rows' (each costs one
#: quadrature: about a second for both sets on one core at the small scale)
ENVELOPE_DRAWS = 4000
#: the check's own random stream, so that it neither depends on nor moves the training's
ENVELOPE_SEED = 20261220
#: mean KL over the envelope (nats per draw) above which the guide is not trusted beyond the
#: training maneuvers: above the six demo seeds' 0.14-0.20 and the paper-scale study runs'
#: 0.03-0.04, an eighth of the 2.3 of the one guide measured to miss (see above)
ENVELOPE_KL_LIMIT = 0.3


@dataclass(frozen=True)
class EnvelopeCheck:
    """KL(p_theta(mu | F) || q) of draws from the model, nats per draw: over the envelope of
    the training and held-out rows' states and at the training rows' own states (mean,
    median, share > 1 nat)."""

    envelope_kl_mean: float
    envelope_kl_median: float
    envelope_share_over_1: float
    rows_kl_mean: float
    rows_kl_median: float
    rows_share_over_1: float
    draws: int

    def to_dict(self) -> dict:
        return asdict(self)


@torch.no_grad()
def mass_covering_kl(model, guide, inputs: Tensor, obs: Tensor) -> Tensor:
    """Per row, KL(p_theta(mu | F) || q(mu | F)) on the exact posterior's quadrature nodes
    (the trapezoid rule; the posterior's density from its normalized weights)."""
    nodes, w = grid_posterior(model, inputs, obs)
    density = w / trapezoid_widths(nodes)  # the normalized exp(log_joint) at the nodes
    log_p = torch.log(density.clamp_min(torch.finfo(w.dtype).tiny))  # float32's floor
    log_q = guide.posterior(inputs, obs).log_prob(nodes)
    # where p has no mass no term, whatever q says (a bounded q is -inf outside its support)
    return torch.where(w > 0, w * (log_p - log_q), torch.zeros_like(w)).sum(0)


def simulated_kl(model, guide, states: Tensor) -> Tensor:
    """Per state, mu from the model's prior and F from its likelihood there, scored by
    :func:`mass_covering_kl`: how far the guide is from its model's posterior at states that
    need no data (the check's and the adaptive envelope's score; the global stream draws)."""
    with torch.no_grad():
        mu = model.prior_dist(states).sample()
        return mass_covering_kl(model, guide, states, model.likelihood_dist(mu, states).sample())


def _summary(kl: Tensor) -> tuple[float, float, float]:
    return float(kl.mean()), float(kl.median()), float((kl > 1.0).float().mean())


def run_envelope_check(model, guide, inputs: Tensor, draws: int = ENVELOPE_DRAWS,
                       seed: int = ENVELOPE_SEED, held_out: Tensor | None = None,
                       ) -> EnvelopeCheck:
    """The check on the training rows' states ``inputs`` (N, 3): ``draws`` states over their
    envelope (widened to ``held_out``'s extremes, as the refit's:
    :class:`~rfe_pyro.inference.objectives.StateEnvelope`) and ``draws`` of the rows (with
    replacement when there are fewer), at each mu from the model's prior and F from its
    likelihood, all under ``seed`` (the global random stream is left as it was)."""
    if draws < 1:
        raise ValueError(f"draws must be >= 1, got {draws}")
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        env = StateEnvelope(inputs, held_out).sample(draws).to(inputs.dtype)
        rows = inputs[torch.randint(len(inputs), (draws,))]
        kl_env, kl_rows = simulated_kl(model, guide, env), simulated_kl(model, guide, rows)
    return EnvelopeCheck(*_summary(kl_env), *_summary(kl_rows), draws=draws)


_WHERE = "envelope of the training and held-out rows' states"


def check_envelope(result: EnvelopeCheck | dict, limit: float = ENVELOPE_KL_LIMIT,
                   ) -> tuple[bool, str]:
    """(passed, message): whether the guide's mean KL over the envelope is within ``limit``."""
    r = result if isinstance(result, dict) else result.to_dict()
    kl, share, rows = r["envelope_kl_mean"], r["envelope_share_over_1"], r["rows_kl_mean"]
    if kl <= limit:
        return True, (f"the guide is within {kl:.3f} nats per draw of its model's exact "
                      f"posterior over the {_WHERE} ({rows:.3f} at the training rows' own)")
    return False, (f"the guide is {kl:.2f} nats per draw from its model's exact posterior "
                   f"over the {_WHERE} ({100 * share:.0f} % of draws "
                   f"over 1 nat; {rows:.3f} at the training rows' own): estimates at states the "
                   "training maneuvers do not reach (e.g. braking in a turn) may be wrong; "
                   "give the refit more steps (--guide-steps) or more training maneuvers")


class AdaptiveEnvelope(StateEnvelope):
    """The refit's envelope drawn where the guide is worst (``guide_states`` "adaptive").

    :meth:`refresh` draws ``pool`` states evenly over the envelope, (mu, F) at each from the
    frozen model, and scores each by the check's per-draw KL(p_theta(mu | F) || q); until
    the next refresh :meth:`replace` draws the envelope's share of a batch from that pool,
    each state with probability half uniform, half in proportion to its KL. The minimum
    of the refit stays the model's exact posterior at every state (the state distribution
    keeps full support); only where the guide's capacity goes moves. A mean KL below
    ``kl_floor`` counts as that floor, so that an exact guide is drawn at evenly, not by
    its rounding noise.

    Measured (a scratch version with the same draws, six demo seeds, 4,000 refit steps,
    stop 33): the refit's held-out objective better on 2 seeds and worse on 4 (mean
    -0.005 nats/row), the envelope KL 0.128 against 0.135; so not the default."""

    def __init__(self, inputs: Tensor, held_out: Tensor | None = None, pool: int = 4000,
                 kl_floor: float = 0.01) -> None:
        super().__init__(inputs, held_out)
        if pool < 1 or kl_floor <= 0:
            raise ValueError(f"AdaptiveEnvelope needs pool >= 1 and kl_floor > 0, got {pool} "
                             f"and {kl_floor}")
        self.pool, self.kl_floor = pool, kl_floor
        self.states: Tensor | None = None
        self.weights: Tensor | None = None

    def refresh(self, model, guide, seed: int) -> None:
        """Draw the pool and its weights under ``seed`` (the global stream is left as it
        was)."""
        with torch.random.fork_rng():
            torch.manual_seed(seed)
            x = self.sample(self.pool)
            kl = simulated_kl(model, guide, x).clamp(min=0).double()
        n = len(x)
        self.states = x
        self.weights = 0.5 / n + 0.5 * kl / kl.sum().clamp(min=n * self.kl_floor)

    def draw(self, n: int) -> Tensor:
        """``n`` states from the pool by weight (what :meth:`replace` puts in a batch)."""
        if self.states is None:
            raise RuntimeError("AdaptiveEnvelope.replace before refresh: nothing drawn yet")
        return self.states[torch.multinomial(self.weights, n, replacement=True)]
