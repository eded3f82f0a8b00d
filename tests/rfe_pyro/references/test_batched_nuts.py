"""The batched 1-D NUTS samples known posteriors of any width, reproducibly, like Pyro's."""

from __future__ import annotations

import math

import arviz as az
import numpy as np
import pytest
import torch

from rfe_pyro.references.batched_nuts import nuts_1d, warmup_windows


def _standardized_errors(samples: np.ndarray, mean: np.ndarray, sd: np.ndarray) -> np.ndarray:
    """Each chain's (sample mean - exact mean) / (sd / sqrt(ESS)): N(0, 1) for a sampler
    without error whose ESS is right."""
    ess = np.array([az.ess(samples[:, i]) for i in range(samples.shape[1])])
    return (samples.mean(0) - mean) / sd * np.sqrt(ess)


def test_stan_windows() -> None:
    # Stan's windows for its default buffers (75 / 25 / 50) and for a short warmup
    assert warmup_windows(300) == [(75, 99), (100, 149), (150, 249)]
    assert warmup_windows(1000) == [(75, 99), (100, 149), (150, 249), (250, 449),
                                    (450, 949)]
    assert warmup_windows(100) == [(15, 89)]
    assert warmup_windows(10) == []


@pytest.mark.parametrize("target", ["gauss", "gumbel"])
def test_chains_of_any_width_sample_the_posterior(target: str) -> None:
    c = 30
    s = torch.logspace(-3, 0, c, dtype=torch.float64)  # widths over three decades
    m = torch.linspace(-1.0, 1.0, c, dtype=torch.float64)
    if target == "gauss":
        pot, mean, sd = (lambda q: 0.5 * ((q - m) / s) ** 2), m, s
    else:  # skewed: U = z + exp(-z), z = (q - m) / s
        pot = lambda q: (q - m) / s + torch.exp(-(q - m) / s)  # noqa: E731
        mean, sd = m + 0.5772156649 * s, math.pi / math.sqrt(6) * s
    r = nuts_1d(pot, torch.zeros(c, dtype=torch.float64), warmup=300, draws=2500, seed=0)
    x = r.samples.numpy()
    z = _standardized_errors(x, mean.numpy(), sd.numpy())
    assert abs(z.mean()) < 0.5 and 0.7 < z.std() < 1.4 and np.abs(z).max() < 4.0, z
    # every chain's draws in units of its own width pool into one sample of the standard
    # shape: its sd and quantiles within their error (measured on the Gumbel: pooled sd
    # 0.965 and a 95 % quantile 0.12 low at 1,000 draws per chain, sd 1.002 and 0.998 at
    # 4,000, two seeds: a long tail is slow to fill)
    pooled = ((x - mean.numpy()) / sd.numpy()).ravel()
    ref = (np.random.default_rng(0).standard_normal(10**6) if target == "gauss"
           else -np.log(-np.log(np.random.default_rng(0).random(10**6))) - 0.5772156649)
    ref = ref / (1.0 if target == "gauss" else math.pi / math.sqrt(6))
    assert abs(pooled.std() - 1) < 0.05, pooled.std()
    qs = [0.05, 0.25, 0.5, 0.75, 0.95]
    assert np.allclose(np.quantile(pooled, qs), np.quantile(ref, qs), atol=0.08)
    assert not np.allclose(np.quantile(1.1 * pooled, qs), np.quantile(ref, qs), atol=0.08)
    assert int(r.divergences.sum()) <= 0.001 * x.size
    # the adapted step in units of each chain's own width: the same for every width
    unit = (r.step_size * r.inv_mass.sqrt() / s).numpy()
    assert 0.5 < unit.min() and unit.max() < 2.0, unit
    # the check cuts both ways: draws a fifth of an sd off are far from N(0, 1)
    assert abs(_standardized_errors(x + 0.2 * sd.numpy(), mean.numpy(),
                                    sd.numpy()).mean()) > 3.0


def test_a_hard_wall_is_a_divergence_and_the_rest_still_samples() -> None:
    c = 10
    s = torch.logspace(-2, 0, c, dtype=torch.float64)
    pot = lambda q: torch.where(q > 0, q / s, torch.inf)  # noqa: E731  # Exponential(1/s)
    r = nuts_1d(pot, s.clone(), warmup=200, draws=1000, seed=3)
    assert int(r.divergences.sum()) > 0  # leapfrog steps through q = 0 are divergences
    z = _standardized_errors(r.samples.numpy(), s.numpy(), s.numpy())
    assert abs(z.mean()) < 0.6 and np.abs(z).max() < 4.0, z
    assert (r.samples > 0).all()


def test_same_seed_same_draws_and_chains_do_not_see_each_other() -> None:
    pot = lambda q: 0.5 * (q / torch.tensor([0.1, 1.0, 0.01])) ** 2  # noqa: E731
    a = nuts_1d(pot, torch.zeros(3), warmup=60, draws=50, seed=4)
    b = nuts_1d(pot, torch.zeros(3), warmup=60, draws=50, seed=4)
    assert torch.equal(a.samples, b.samples) and torch.equal(a.tree_depth, b.tree_depth)
    other = nuts_1d(pot, torch.zeros(3), warmup=60, draws=50, seed=5)
    assert not torch.equal(a.samples, other.samples)
    # chain 1's target replaced: chain 0's energy and gradient are unchanged, so only the
    # shared random stream ties them, and chain 0 still samples its own N(0, 0.1^2)
    w = nuts_1d(lambda q: 0.5 * (q / torch.tensor([0.1, 3.0, 0.01])) ** 2, torch.zeros(3),
                warmup=200, draws=800, seed=4)
    assert abs(float(w.samples[:, 0].std()) / 0.1 - 1) < 0.1


def test_a_start_outside_the_support_is_refused() -> None:
    with pytest.raises(ValueError, match="not finite"):
        nuts_1d(lambda q: torch.where(q > 0, q, torch.inf), torch.tensor([1.0, -1.0]),
                warmup=10, draws=10)
    with pytest.raises(ValueError, match="target_accept"):
        nuts_1d(lambda q: q**2, torch.zeros(2), warmup=10, draws=10, target_accept=1.0)


def test_extended_chains_draw_until_the_slowest_is_done() -> None:
    # eleven Gaussians of three decades of width beside one Student-t(1.5), whose tails
    # need deeper trees: extended, the Gaussians keep drawing while it finishes, and the
    # draws kept, evenly spaced over all of theirs, carry more effective samples
    c, draws = 12, 1000
    s = torch.logspace(-2, 0, c, dtype=torch.float64)
    heavy = torch.arange(c) == c - 1

    def pot(q: torch.Tensor) -> torch.Tensor:
        z = q / s
        return torch.where(heavy, 1.25 * torch.log1p(z**2 / 1.5), 0.5 * z**2)

    runs = {ext: nuts_1d(pot, torch.zeros(c, dtype=torch.float64), warmup=300, draws=draws,
                         seed=0, extend=ext) for ext in (False, True)}
    assert (runs[False].iterations == draws).all()
    r = runs[True]
    assert r.samples.shape == (draws, c) and int(r.iterations.min()) == draws
    gauss = ~heavy
    assert float(r.iterations[gauss].double().median()) > 1.3 * draws, r.iterations
    ess = {k: np.array([az.ess(v.samples[:, i].numpy()) for i in range(c)])[gauss.numpy()]
           for k, v in runs.items()}
    assert np.median(ess[True] / ess[False]) > 1.2, ess
    z = _standardized_errors(r.samples[:, gauss].numpy(), np.zeros(c - 1),
                             s[gauss].numpy())
    assert abs(z.mean()) < 0.8 and np.abs(z).max() < 4.0, z
    sd = r.samples[:, gauss].std(0) / s[gauss]
    assert (abs(sd - 1) < 0.15).all(), sd


def test_jitter_varies_each_iterations_step_and_keeps_the_posterior() -> None:
    # Stan's step-size jitter: each iteration's step is the adapted one times a uniform
    # factor in [1 - jitter, 1 + jitter]; the draws still sample the skewed target, and the
    # shorter steps show as deeper trees (measured: 0 % of depth >= 4 without, 4.7 % with 0.9,
    # over 30 chains x 1,000 draws)
    c = 30
    s = torch.logspace(-3, 0, c, dtype=torch.float64)
    m = torch.linspace(-1.0, 1.0, c, dtype=torch.float64)
    pot = lambda q: (q - m) / s + torch.exp(-(q - m) / s)  # noqa: E731  # a Gumbel
    runs = {j: nuts_1d(pot, torch.zeros(c, dtype=torch.float64), warmup=300, draws=1000,
                       seed=0, jitter=j) for j in (0.0, 0.9)}
    deep = {j: float((r.tree_depth >= 4).double().mean()) for j, r in runs.items()}
    assert deep[0.0] < 0.002 and deep[0.9] > 0.01, deep
    x = runs[0.9].samples.numpy()
    mean, sd = (m + 0.5772156649 * s).numpy(), (math.pi / math.sqrt(6) * s).numpy()
    z = _standardized_errors(x, mean, sd)
    assert abs(z.mean()) < 0.5 and 0.7 < z.std() < 1.4 and np.abs(z).max() < 4.0, z
    assert abs(((x - mean) / sd).std() - 1) < 0.05
    # the jittered steps come from the seed: a short run twice gives the same draws
    short = [nuts_1d(pot, torch.zeros(c, dtype=torch.float64), warmup=100, draws=50, seed=0,
                     jitter=0.9).samples for _ in range(2)]
    assert torch.equal(short[0], short[1])
    with pytest.raises(ValueError, match="jitter"):
        nuts_1d(pot, torch.zeros(c, dtype=torch.float64), warmup=10, draws=10, jitter=1.0)
