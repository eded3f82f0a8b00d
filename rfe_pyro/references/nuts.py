"""Reference posteriors under a trained tire model: NUTS and exact 1-D quadrature.

The model is the very one used for training (its decoder fixed: its weights are plain
tensors, not sample sites), run unchanged under Pyro's NUTS on a subset of rows. Because
mu is one-dimensional per row, the exact posterior under the same model is also computable
on a grid, which checks NUTS itself.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch
from pyro.infer import MCMC, NUTS
from pyro.infer.autoguide.initialization import init_to_median
from torch import nn

from rfe_pyro.data.schema import excitation
from rfe_pyro.data.tensors import TireData
from rfe_pyro.inference.objectives import prior_span
from rfe_pyro.nets import frozen
from rfe_pyro.processes import from_bytes, spawn_pool, spawnable, to_bytes
from rfe_pyro.references.batched_nuts import nuts_1d
from rfe_pyro.references.oracle import GridPosterior, grid_read_outs

__all__ = ["select_rows", "NutsResult", "run_nuts", "run_nuts_per_row", "run_nuts_per_row_pyro",
           "chain_starts", "quadrature_posterior", "log_joint_grid", "ROWS_PER_BLOCK",
           "MAX_TREE_DEPTH", "NUTS_DEFAULTS"]

#: rows whose chains run side by side in one batched NUTS (a block per worker at a time);
#: the seeds follow the blocks, so the draws do not depend on the number of workers
ROWS_PER_BLOCK = 100
#: the deepest NUTS tree (2^8 - 1 leapfrog steps), as Pyro's per-row runs used
MAX_TREE_DEPTH = 8
#: each NUTS run's default (chains, draws per chain): the batched per-row sampler runs 16
#: chains side by side at little more than the cost of one (measured, the default recipe's
#: four paper-scale runs, 200 rows each: W1 to the exact posterior at most 0.028-0.047 sd on
#: every row, 117-172 s on 2 cores; 4 chains: 0.10 sd, 250 s with lockstep trees); Pyro's
#: samplers pay for every chain
NUTS_DEFAULTS = {"per-row": (16, 1000), "per-row-pyro": (2, 500), "joint": (2, 500)}


def select_rows(data: TireData, n: int = 200, seed: int = 0) -> np.ndarray:
    """Indices of ``n`` rows spanning excitation (|kappa|/0.02, |alpha|/0.05 quantile bins)
    and friction: a stratified draw, so that the subset is not all low-excitation rows."""
    if n < 1 or n > len(data):
        raise ValueError(f"points must be in [1, {len(data)}], got {n}")
    x = data.inputs.numpy()
    e = excitation(x[:, 0], x[:, 1])
    mu = np.nan_to_num(data.mu.numpy(), nan=0.5)
    eb = np.digitize(e, np.quantile(e, [0.25, 0.5, 0.75, 0.9]))
    mb = np.digitize(mu, [0.35, 0.65])
    strata = eb * 3 + mb
    rng = np.random.default_rng(seed)
    groups = [np.flatnonzero(strata == s) for s in np.unique(strata)]
    out: list[int] = []
    while len(out) < n:
        for g in groups:
            left = np.setdiff1d(g, out, assume_unique=False)
            if len(left) and len(out) < n:
                out.append(int(rng.choice(left)))
    return np.sort(np.asarray(out))


@dataclass(frozen=True)
class NutsResult:
    samples: np.ndarray  # (chains, draws, N)
    idata: object  # arviz.InferenceData from az.from_pyro, chains concatenated
    seconds: float
    divergences: int
    step_sizes: list[float]
    max_tree_depth: int = -1  # the deepest tree of any chain (-1: not recorded)


def run_nuts(model: nn.Module, data: TireData, chains: int = NUTS_DEFAULTS["joint"][0],
             warmup: int = 300, draws: int = NUTS_DEFAULTS["joint"][1], seed: int = 0,
             progress: bool = False) -> NutsResult:
    """NUTS over the rows' mu with the model's decoder fixed. Chains run one after another
    in this process (seeds seed, seed+1, ...), each an ``MCMC`` turned into InferenceData by
    ``az.from_pyro`` and concatenated along ``chain``."""
    import arviz as az
    import pyro

    if chains < 1 or warmup < 1 or draws < 1:
        raise ValueError("chains, warmup and draws must be >= 1")
    parts, samples, div, steps = [], [], 0, []
    t0 = time.perf_counter()
    for c in range(chains):
        pyro.set_rng_seed(seed + c)
        # start at the prior's median: a learned decoder can have spurious, nearly massless
        # local modes far outside the physical range that trap a chain started at random
        kernel = NUTS(model, adapt_step_size=True, adapt_mass_matrix=True, max_tree_depth=8,
                      init_strategy=init_to_median(num_samples=51))
        mcmc = MCMC(kernel, num_samples=draws, warmup_steps=warmup, num_chains=1,
                    disable_progbar=not progress)
        mcmc.run(data.inputs, data.obs)
        samples.append(mcmc.get_samples()["mu"].numpy())
        diag = mcmc.diagnostics()
        div += sum(len(v) for v in diag.get("divergences", {}).values())
        steps.append(float(kernel.step_size))
        parts.append(az.from_pyro(mcmc, log_likelihood=False))
    seconds = time.perf_counter() - t0
    idata = parts[0] if chains == 1 else az.concat(*parts, dim="chain")
    return NutsResult(np.stack(samples), idata, seconds, div, steps)


def _nuts_block(task: tuple) -> tuple[np.ndarray, int, list[float], int]:
    """One block of rows: batched NUTS (:func:`nuts_1d`) on every (chain, row) at once,
    each with its own tree and adaptation, every chain drawing until the block's slowest
    has its draws (``extend``: measured on the discrete seed-1 run's second block, the
    same 6,889 calls, a median chain's iterations 2.3 times its draws, the lowest ESS of
    a row 1,046 -> 2,558 and its W1 to the exact posterior 0.088 -> 0.047 sd). Returns
    samples (chains, draws, rows), the divergences, the per-chain step sizes and the
    largest tree depth."""
    model, inputs, obs, starts, seed, chains, warmup, draws = task
    torch.set_num_threads(1)
    model = from_bytes(model) if isinstance(model, bytes) else model
    x, f = inputs.repeat(chains, 1), obs.repeat(chains, 1)  # chain-major copies
    with frozen(model):
        r = nuts_1d(lambda mu: -model.log_joint(mu, x, f), starts.T.reshape(-1), warmup,
                    draws, seed=seed, max_tree_depth=MAX_TREE_DEPTH, extend=True)
    n = len(inputs)
    samples = r.samples.reshape(draws, chains, n).permute(1, 0, 2).double().numpy()
    return (samples, int(r.divergences.sum()), r.step_size.tolist(),
            int(r.tree_depth.max()))


def _nuts_rows(task: tuple) -> tuple[np.ndarray, int, list[float], int]:
    """One block of rows under Pyro's NUTS, one row and chain at a time, each with its own
    adaptation. Returns as :func:`_nuts_block` (the tree depth not recorded: -1)."""
    import pyro

    model, inputs, obs, starts, seed, chains, warmup, draws = task
    torch.set_num_threads(1)
    model = from_bytes(model) if isinstance(model, bytes) else model
    out = np.empty((chains, draws, len(inputs)))
    div, steps = 0, []
    for j in range(len(inputs)):
        x, f = inputs[j: j + 1], obs[j: j + 1]

        def potential(params, x=x, f=f):
            return -model.log_joint(params["mu"], x, f).sum()

        for c in range(chains):
            pyro.set_rng_seed(seed + j * chains + c)
            kernel = NUTS(potential_fn=potential, adapt_step_size=True,
                          adapt_mass_matrix=True, max_tree_depth=MAX_TREE_DEPTH)
            mcmc = MCMC(kernel, num_samples=draws, warmup_steps=warmup, num_chains=1,
                        initial_params={"mu": starts[j: j + 1, c].clone()},
                        disable_progbar=True)
            mcmc.run()
            out[c, :, j] = mcmc.get_samples()["mu"][:, 0].double().numpy()
            div += sum(len(v) for v in mcmc.diagnostics().get("divergences", {}).values())
            steps.append(float(kernel.step_size))
    return out, div, steps, -1


def run_nuts_per_row(model: nn.Module, data: TireData,
                     chains: int = NUTS_DEFAULTS["per-row"][0], warmup: int = 300,
                     draws: int = NUTS_DEFAULTS["per-row"][1], seed: int = 0, workers: int = 2,
                     progress: bool = False) -> NutsResult:
    """NUTS on each row's posterior of mu separately (the decoder fixed): every row and
    chain gets its own trees, step size and mass adaptation, which a joint chain over all
    rows cannot give rows whose posteriors differ by orders of magnitude in width. The
    chains of a block of :data:`ROWS_PER_BLOCK` rows run side by side
    (:func:`~rfe_pyro.references.batched_nuts.nuts_1d`: one call of the model's log density
    per leapfrog step for all of them); blocks are spread over ``workers`` processes
    (spawned, one intra-op thread each) and seeded by their place, so the draws do not
    depend on ``workers``. A model that cannot be pickled (defined in a notebook's
    ``__main__``) runs in this process. Chains start around the top mode
    (:func:`chain_starts`)."""
    return _run_blocks(_nuts_block, model, data, chains, warmup, draws, seed, workers,
                       progress, ROWS_PER_BLOCK)


def run_nuts_per_row_pyro(model: nn.Module, data: TireData,
                          chains: int = NUTS_DEFAULTS["per-row-pyro"][0], warmup: int = 300,
                          draws: int = NUTS_DEFAULTS["per-row-pyro"][1], seed: int = 0,
                          workers: int = 2, progress: bool = False) -> NutsResult:
    """Pyro's own NUTS on each row's posterior, one row and chain at a time: the
    cross-check of :func:`run_nuts_per_row`'s batched sampler (measured by
    benchmarks/bench_reference.py: 30 times slower per row with a sixteenth of the draws,
    Pyro and autograd overhead on every leapfrog step of every row and chain)."""
    n = max(1, -(-len(data) // (8 * workers)))
    return _run_blocks(_nuts_rows, model, data, chains, warmup, draws, seed, workers,
                       progress, n)


#: the coarse grid of prior quantiles on which :func:`chain_starts` looks for the top mode
_START_LEVELS = torch.linspace(0.01, 0.99, 65)


def chain_starts(model: nn.Module, data: TireData, chains: int) -> torch.Tensor:
    """(N, chains) starting points: spread evenly over the two grid cells around the
    highest log joint on a coarse grid of the prior's quantiles 0.01-0.99 (65 points).

    A learned decoder can have spurious local modes where it extrapolates (measured: a
    mode at mu = 1.9, e^-54 below the posterior's, holding a chain started at the prior's
    0.9 quantile for all its draws), so chains start in the basin of the top mode, as an
    optimization-based initialization would; NUTS then has to find the posterior's shape
    on its own, and the comparison with quadrature judges it."""
    n, dt = len(data), data.inputs.dtype
    with torch.no_grad():
        grid = model.prior_dist(data.inputs).icdf(
            _START_LEVELS[:, None].expand(-1, n).to(dt))  # (G, N)
        top = model.log_joint(grid, data.inputs, data.obs).argmax(0)
    k = top.clamp(1, len(_START_LEVELS) - 2)[None]
    lo, hi = grid.gather(0, k - 1)[0], grid.gather(0, k + 1)[0]
    frac = ((torch.arange(chains) + 0.5) / chains).to(dt)
    return lo[:, None] + (hi - lo)[:, None] * frac[None, :]


def _run_blocks(work, model: nn.Module, data: TireData, chains: int, warmup: int,
                draws: int, seed: int, workers: int, progress: bool,
                rows_per_block: int) -> NutsResult:
    import arviz as az
    from tqdm.auto import tqdm

    if chains < 1 or warmup < 1 or draws < 1:
        raise ValueError("chains, warmup and draws must be >= 1")
    n = len(data)
    start = chain_starts(model, data, chains)
    pool_ok = workers > 1 and spawnable(model)
    sent = to_bytes(model) if pool_ok else model
    blocks = [np.arange(i, min(i + rows_per_block, n)) for i in range(0, n, rows_per_block)]
    tasks = [(sent, data.inputs[i], data.obs[i], start[i], seed * 100003 + 7919 * b, chains,
              warmup, draws) for b, i in enumerate(blocks)]
    t0 = time.perf_counter()
    if pool_ok:
        with spawn_pool(workers) as pool:
            results = list(tqdm(pool.map(work, tasks), total=len(tasks), desc="NUTS",
                                disable=not progress))
    else:  # one worker, or a user's module from a notebook's __main__: run here
        results = [work(t) for t in tqdm(tasks, desc="NUTS", disable=not progress)]
    samples = np.concatenate([r[0] for r in results], axis=2)
    seconds = time.perf_counter() - t0
    idata = az.from_dict(posterior={"mu": samples})
    return NutsResult(samples, idata, seconds, sum(r[1] for r in results),
                      [float(np.median([s for r in results for s in r[2]]))],
                      max(r[3] for r in results))


def log_joint_grid(model: nn.Module, data: TireData, grid: torch.Tensor,
                   chunk: int = 256) -> torch.Tensor:
    """log p(F, mu | state) on ``grid`` (G,) for every row: (N, G), the model's own terms."""
    out = []
    with torch.no_grad():
        for i in range(0, len(grid), chunk):
            mu = grid[i: i + chunk, None].expand(-1, len(data)).to(data.inputs.dtype)
            out.append(model.log_joint(mu, data.inputs, data.obs).T.double())
    return torch.cat(out, 1)


def quadrature_posterior(model: nn.Module, data: TireData, grid_size: int = 12001,
                         span: tuple[float, float] | None = None) -> GridPosterior:
    """The exact posterior of mu per row under the model, by quadrature on a grid over the
    prior's support; for an unbounded prior over its location +- 12 scales (a learned decoder
    can put modes far outside the physical range, and NUTS finds them)."""
    lo, hi = span if span is not None else prior_span(model.prior, 12.0)
    eps = 1e-6 * (hi - lo)
    grid = torch.linspace(lo + eps, hi - eps, grid_size, dtype=torch.float64)
    lp = log_joint_grid(model, data, grid)
    if not torch.isfinite(data.mu).all():
        r = grid_read_outs(grid, lp)
        return GridPosterior(grid.numpy(), r["density"].numpy(), r["mean"].numpy(),
                             r["sd"].numpy(), None, None, r["log_norm"].numpy())
    t = data.mu.double().clamp(lo + eps, hi - eps)
    with torch.no_grad():
        tt = t.to(data.inputs.dtype)
        lt = model.log_joint(tt, data.inputs, data.obs).double()
    r = grid_read_outs(grid, torch.cat([lp, lt[:, None]], 1), t)
    return GridPosterior(grid.numpy(), r["density"].numpy(), r["mean"].numpy(),
                         r["sd"].numpy(), r["nll"].numpy(), r["pit"].numpy(),
                         r["log_norm"].numpy())  # the log joint includes the prior: log p(F)
