"""NUTS on many independent 1-D posteriors at once: one chain per (row, chain), side by side.

Every chain has its own tree, step size (dual averaging) and inverse mass (Stan's windowed
variance adaptation), exactly as if it ran alone: each call of the potential advances
every chain's own iteration by one leapfrog step (:class:`_Chains`). A tiny decoder costs
about the same for one row as for a few hundred (Python and autograd overhead), so
batching is what makes per-row NUTS affordable: Pyro's NUTS per row spends that overhead
on every leapfrog step of every row.

The transition is Stan's multinomial NUTS (Betancourt 2017): the subtree doubles in a
random direction, its sample is drawn in proportion to exp(-H) over its leaves (uniform
progressive sampling, leaf by leaf), the tree's sample moves to it with probability
min(1, W_subtree / W_tree) (biased progressive sampling), and the iteration ends at a
divergence (H - H0 > 1000), when the generalized U-turn criterion (rho · p#) fails for a
block of the subtree as its last leaf is built, or when it fails for the whole tree.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["BatchedNutsResult", "nuts_1d", "warmup_windows"]

#: a leaf whose energy exceeds the start's by this much is a divergence (Stan's 1000)
DIVERGENCE = 1000.0
_LOG_08 = math.log(0.8)  # the step-size heuristic's acceptance threshold (Stan, Pyro)


@dataclass(frozen=True)
class BatchedNutsResult:
    samples: Tensor  # (draws, C)
    step_size: Tensor  # (C,) after warmup
    inv_mass: Tensor  # (C,) the adapted posterior variance
    divergences: Tensor  # (C,) during sampling (every iteration of an extended chain)
    tree_depth: Tensor  # (draws, C), uint8
    accept: Tensor  # (C,) mean acceptance statistic during sampling (likewise)
    leapfrog_calls: int  # lockstep potential-and-gradient calls, warmup included
    iterations: Tensor  # (C,) sampling iterations run: ``draws``, more where extended


def warmup_windows(warmup: int, init: int = 75, term: int = 50,
                   base: int = 25) -> list[tuple[int, int]]:
    """The slow adaptation windows (first, last iteration, 0-based) in which the inverse
    mass is estimated: Stan's windows of 25, 50, 100, ... iterations between an initial
    and a final fast buffer, the last window stretched to the final buffer; for a warmup
    too short for those buffers they shrink to 15 % and 10 % as in Stan."""
    if warmup < 20:
        return []
    if init + term + base > warmup:
        init, term = int(0.15 * warmup), int(0.1 * warmup)
        base = warmup - init - term
    last = warmup - term - 1
    windows, start, size = [], init, base
    end = start + size - 1
    while True:
        windows.append((start, end))
        if end >= last:
            return windows
        size *= 2
        start, end = end + 1, end + size
        if end + 2 * size > last:  # no room for one more doubled window: take the rest
            end = last


class _Potential:
    """U(q) and dU/dq for a batch of independent 1-D positions; a non-finite U is +inf with
    zero gradient, which makes that leaf a divergence."""

    def __init__(self, fn: Callable[[Tensor], Tensor]) -> None:
        self.fn = fn
        self.calls = 0

    def __call__(self, q: Tensor) -> tuple[Tensor, Tensor]:
        self.calls += 1
        with torch.enable_grad():
            x = q.detach().requires_grad_(True)
            u = self.fn(x)
            (g,) = torch.autograd.grad(u.sum(), x)
        u, g = u.detach(), g.detach()
        bad = ~(torch.isfinite(u) & torch.isfinite(g))
        return torch.where(bad, torch.inf, u), torch.where(bad, 0.0, g)


def _leapfrog(pot: _Potential, q: Tensor, p: Tensor, g: Tensor, eps: Tensor,
              inv_mass: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    p = p - 0.5 * eps * g
    q = q + eps * inv_mass * p
    u, g = pot(q)
    return q, p - 0.5 * eps * g, u, g


def _find_step_size(pot: _Potential, q: Tensor, u: Tensor, g: Tensor, inv_mass: Tensor,
                    gen: torch.Generator, eps: Tensor) -> Tensor:
    """Stan's heuristic per chain: double or halve until one leapfrog step's acceptance
    crosses 0.8 (at most 40 changes); the first trial past the crossing is kept."""
    p = torch.randn(q.shape, generator=gen, dtype=q.dtype) / inv_mass.sqrt()
    h0 = u + 0.5 * inv_mass * p**2

    def log_accept(e: Tensor) -> Tensor:
        _, p1, u1, _ = _leapfrog(pot, q, p, g, e, inv_mass)
        return torch.nan_to_num(h0 - (u1 + 0.5 * inv_mass * p1**2), nan=-torch.inf)

    direction = torch.where(log_accept(eps) > _LOG_08, 1.0, -1.0).to(q.dtype)
    moving = torch.ones_like(q, dtype=torch.bool)
    for _ in range(40):
        trial = eps * 2.0**direction
        cont = moving & (direction * (log_accept(trial) - _LOG_08) > 0)
        eps = torch.where(moving, trial, eps)
        moving = cont
        if not moving.any():
            break
    return eps


class _DualAveraging:
    """Hoffman & Gelman's dual averaging of log step size with Stan's constants, per chain:
    each chain updates (``mask``) when its own iteration ends and restarts on its own."""

    def __init__(self, eps: Tensor, target: float) -> None:
        self.target = target
        self.mu = torch.log(10 * eps)
        self.h_bar, self.x_bar, self.t = (torch.zeros_like(eps) for _ in range(3))

    def update(self, mask: Tensor, accept: Tensor, eps: Tensor) -> Tensor:
        t = torch.where(mask, self.t + 1, self.t)
        w = 1.0 / (t + 10.0)
        h_bar = (1 - w) * self.h_bar + w * (self.target - accept)
        x = self.mu - t.sqrt() / 0.05 * h_bar
        eta = t.clamp_min(1.0) ** -0.75
        x_bar = eta * x + (1 - eta) * self.x_bar
        self.t = t
        self.h_bar = torch.where(mask, h_bar, self.h_bar)
        self.x_bar = torch.where(mask, x_bar, self.x_bar)
        return torch.where(mask, torch.exp(x), eps)

    def restart(self, mask: Tensor, eps: Tensor) -> None:
        self.mu = torch.where(mask, torch.log(10 * eps), self.mu)
        for name in ("h_bar", "x_bar", "t"):
            setattr(self, name, torch.where(mask, 0.0, getattr(self, name)))

    def final(self) -> Tensor:
        return torch.exp(self.x_bar)


class _Chains:
    """Every chain's NUTS iteration as a state machine advanced one leapfrog step per tick.

    Chains whose trees are shallow start their next iteration while others still build
    deep ones, so a tick costs one call of the potential for all chains and the run takes
    about the largest chain's own number of leapfrog steps (not the sum over iterations of
    the deepest tree among all chains, as lockstep iterations would). No chain's arithmetic
    reads another's state; they share one random stream, whose position depends on which
    chains end an iteration at a tick, so the same seed and the same set of chains give the
    same draws (the per-row runs fix their blocks of rows for that).
    """

    def __init__(self, pot: _Potential, q: Tensor, u: Tensor, g: Tensor, eps: Tensor,
                 gen: torch.Generator, warmup: int, draws: int, max_depth: int,
                 target: float, extend: bool = False, jitter: float = 0.0) -> None:
        c, dt = q.numel(), q.dtype
        self.pot, self.gen, self.dt = pot, gen, dt
        self.warmup, self.draws, self.max_depth = warmup, draws, max_depth
        self.extend, self.jitter = extend, jitter
        self.q, self.u, self.g = q, u, g  # each chain's current state
        # eps: each chain's adapted (nominal) step; step: the one its current iteration uses
        self.eps, self.inv_mass = eps, torch.ones_like(q)
        self.step = eps
        self.da = _DualAveraging(eps, target)
        windows = warmup_windows(warmup)
        self.slow = (windows[0][0], windows[-1][1]) if windows else (warmup, -1)
        self.window_ends = torch.tensor([e for _, e in windows], dtype=torch.long)
        self.w_n, self.w_mean, self.w_m2 = (torch.zeros_like(q) for _ in range(3))
        self.it = torch.zeros(c, dtype=torch.long)  # iterations each chain has finished
        self.out = torch.empty(draws, c, dtype=dt)
        # a byte per draw: an extended chain may keep many times its draws until kept()
        self.depths = torch.empty(draws, c, dtype=torch.uint8)
        self.divergences = torch.zeros(c, dtype=torch.long)
        self.accept_sum = torch.zeros_like(q)
        self.width = 2 ** (max_depth - 1)  # the largest subtree's leaves
        self._sizes = 2 ** torch.arange(1, max_depth)  # the blocks a leaf can complete
        self.P = torch.zeros(c, self.width, dtype=dt)  # the subtree's momenta so far
        self.S = torch.zeros(c, self.width + 1, dtype=dt)  # their running sums
        # every chain's tree state, filled in by its first iteration's start
        self.tree = {k: torch.zeros_like(q) for k in (
            "h0", "log_w", "rho", "acc", "n", "sub_log_w", *(a + b for a in "lrsbx"
                                                              for b in "qpug"))}
        self.tree.update(fwd=torch.zeros(c, dtype=torch.bool), j=torch.zeros_like(self.it),
                         i=torch.zeros_like(self.it))
        self._begin(torch.ones(c, dtype=torch.bool))

    # -- iterations --------------------------------------------------------------------
    def _begin(self, m: Tensor) -> None:
        """Start a new iteration (fresh momentum, a one-point tree) for the chains ``m``."""
        p0 = torch.randn(self.q.shape, generator=self.gen, dtype=self.dt)
        p0 = p0 / self.inv_mass.sqrt()
        step = self.eps
        if self.jitter > 0:  # Stan's jitter: no draw without it, so the bytes stay
            u = torch.rand(self.q.shape, generator=self.gen, dtype=self.dt)
            step = self.eps * (1.0 + self.jitter * (2.0 * u - 1.0))
        self.step = torch.where(m, step, self.step)
        new = {"h0": self.u + 0.5 * self.inv_mass * p0**2,
               "lq": self.q, "lp": p0, "lg": self.g, "rq": self.q, "rp": p0, "rg": self.g,
               "sq": self.q, "su": self.u, "sg": self.g, "rho": p0,
               "acc": torch.zeros_like(p0), "n": torch.zeros_like(p0)}
        new["log_w"] = -new["h0"]
        t = self.tree
        for k, v in new.items():
            t[k] = torch.where(m, v, t[k])
        self._double(m, torch.where(m, 0, t["j"]))

    def _double(self, m: Tensor, j: Tensor) -> None:
        """Begin doubling ``j`` for the chains ``m``: a direction, an empty subtree, the
        integrator at the tree's end on that side."""
        t = self.tree
        fwd = torch.rand(self.q.shape, generator=self.gen) < 0.5
        t["fwd"] = torch.where(m, fwd, t["fwd"])
        t["j"] = j
        t["i"] = torch.where(m, 0, t["i"])
        t["sub_log_w"] = torch.where(m, -torch.inf, t["sub_log_w"])
        for k in ("q", "u", "g"):
            t["b" + k] = torch.where(m, t["s" + k], t["b" + k])
        for k in ("q", "p", "g"):
            edge = torch.where(t["fwd"], t["r" + k], t["l" + k])
            t["x" + k] = torch.where(m, edge, t["x" + k])
        self.S[m, 0] = 0.0

    def done(self) -> bool:
        return bool((self.it >= self.warmup + self.draws).all())

    def _running(self) -> Tensor:
        # extended: every chain iterates until the slowest has its draws (the calls are
        # paid for the slowest anyway); otherwise a chain stops at its own last draw
        if self.extend:
            return torch.ones_like(self.it, dtype=torch.bool)
        return self.it < self.warmup + self.draws

    def tick(self) -> None:
        """One leapfrog step of every chain's current subtree, and what follows from it."""
        t, gen, dt = self.tree, self.gen, self.dt
        running = self._running()
        v = torch.where(t["fwd"], 1.0, -1.0).to(dt)
        q, p, u, g = _leapfrog(self.pot, t["xq"], t["xp"], t["xg"], v * self.step,
                               self.inv_mass)
        t["xq"], t["xp"], t["xg"] = q, p, g
        h = u + 0.5 * self.inv_mass * p**2
        bad = ~torch.isfinite(h) | (h - t["h0"] > DIVERGENCE)
        t["acc"] = t["acc"] + torch.exp(torch.clamp(t["h0"] - h, max=0.0)).nan_to_num(0.0)
        t["n"] = t["n"] + 1
        i = t["i"]
        self.P.scatter_(1, i[:, None], p[:, None])
        s_next = self.S.gather(1, i[:, None])[:, 0] + p
        self.S.scatter_(1, (i + 1)[:, None], s_next[:, None])
        # the subtree's sample: each new leaf replaces it with probability w_leaf / w_sub
        # (uniform progressive sampling: a draw in proportion to exp(-H) over the leaves)
        neg_h = torch.nan_to_num(-h, nan=-torch.inf)
        sub_log_w = torch.logaddexp(t["sub_log_w"], neg_h)
        take = torch.log(torch.rand(q.shape, generator=gen, dtype=dt)) < neg_h - sub_log_w
        t["sub_log_w"] = sub_log_w
        for k, val in (("q", q), ("u", u), ("g", g)):
            t["b" + k] = torch.where(take, val, t["b" + k])
        turned = self._block_turns(i, p, s_next, t["j"])
        invalid = running & (bad | turned)
        complete = running & ~invalid & (i + 1 == 2 ** t["j"])
        # merge a complete subtree (biased progressive sampling, Stan)
        move = complete & (torch.log(torch.rand(q.shape, generator=gen, dtype=dt))
                           < t["sub_log_w"] - t["log_w"])
        for k in ("q", "u", "g"):
            t["s" + k] = torch.where(move, t["b" + k], t["s" + k])
        t["log_w"] = torch.where(complete, torch.logaddexp(t["log_w"], t["sub_log_w"]),
                                 t["log_w"])
        t["rho"] = torch.where(complete, t["rho"] + s_next, t["rho"])
        for k, val in (("q", q), ("p", p), ("g", g)):
            t["r" + k] = torch.where(complete & t["fwd"], val, t["r" + k])
            t["l" + k] = torch.where(complete & ~t["fwd"], val, t["l" + k])
        u_turn = ((self.inv_mass * t["lp"] * t["rho"] <= 0)
                  | (self.inv_mass * t["rp"] * t["rho"] <= 0))
        stop = complete & (u_turn | (t["j"] + 1 >= self.max_depth))
        t["i"] = torch.where(running & ~invalid & ~complete, i + 1, i)
        grow = complete & ~stop
        if grow.any():
            self._double(grow, torch.where(grow, t["j"] + 1, t["j"]))
        ended = invalid | stop
        if ended.any():
            # Stan's depth: the doublings merged into the tree
            self._end(ended, torch.where(stop, t["j"] + 1, t["j"]), invalid & bad)

    def _block_turns(self, i: Tensor, p: Tensor, s_next: Tensor, j: Tensor) -> Tensor:
        """Whether a block of 2, 4, ... leaves that the new leaf ``i`` completes (the whole
        subtree included) fails the U-turn criterion (signs only: the inverse mass > 0).
        Every block size at once, (chains, sizes): a loop over the sizes cost a handful of
        small tensor calls each, most of a tick's time at a few dozen chains (measured:
        1.2 of 7.7 s for 30 chains x 1,300 iterations); the arithmetic per block is the
        same, so the draws are too."""
        sizes = self._sizes
        ends = ((i[:, None] + 1) % sizes == 0) & (sizes <= 2 ** j[:, None])
        a = (i[:, None] + 1 - sizes).clamp_min(0)
        rho = s_next[:, None] - self.S.gather(1, a)
        first = self.P.gather(1, a)
        return (ends & ((first * rho <= 0) | (p[:, None] * rho <= 0))).any(1)

    def _end(self, m: Tensor, depth: Tensor, diverged: Tensor) -> None:
        """Finish the iteration of the chains ``m``: their new state, adaptation or the
        draw's record, then the next iteration."""
        t = self.tree
        self.q = torch.where(m, t["sq"], self.q)
        self.u = torch.where(m, t["su"], self.u)
        self.g = torch.where(m, t["sg"], self.g)
        acc = t["acc"] / t["n"].clamp_min(1.0)
        it = self.it
        warm = m & (it < self.warmup)
        if warm.any():
            self._adapt(warm, acc)
        keep = m & (it >= self.warmup)
        if keep.any():
            k = (it - self.warmup).clamp_min(0)
            cols = torch.nonzero(keep)[:, 0]
            if int(k[cols].max()) >= len(self.out):  # an extended chain: room for more
                self.out = torch.cat([self.out, torch.empty_like(self.out)])
                self.depths = torch.cat([self.depths, torch.empty_like(self.depths)])
            self.out[k[cols], cols] = self.q[cols]
            self.depths[k[cols], cols] = depth[cols].to(torch.uint8)
            self.divergences += (keep & diverged).long()
            self.accept_sum += torch.where(keep, acc, 0.0)
        self.it = torch.where(m, it + 1, it)
        again = m & self._running()
        if again.any():
            self._begin(again)

    def kept(self) -> tuple[Tensor, Tensor, Tensor]:
        """``draws`` draws per chain and their tree depths, evenly spaced over each chain's
        sampling iterations (all of them where a chain ran only ``draws``), and the number
        of those iterations."""
        n = self.it - self.warmup
        k = torch.arange(self.draws)[:, None]
        idx = (k * n[None, :]) // self.draws  # (draws, C): 0 .. n - 1, the spacing n / draws
        return self.out.gather(0, idx), self.depths.gather(0, idx), n

    def _adapt(self, m: Tensor, acc: Tensor) -> None:
        it = self.it
        self.eps = self.da.update(m, acc, self.eps)
        inside = m & (it >= self.slow[0]) & (it <= self.slow[1])
        # Welford's running variance of the window's states
        n = torch.where(inside, self.w_n + 1, self.w_n)
        d = self.q - self.w_mean
        mean = torch.where(inside, self.w_mean + d / n.clamp_min(1.0), self.w_mean)
        self.w_m2 = torch.where(inside, self.w_m2 + d * (self.q - mean), self.w_m2)
        self.w_n, self.w_mean = n, mean
        ends = m & torch.isin(it, self.window_ends)
        if ends.any():
            var = self.w_m2 / (self.w_n - 1).clamp_min(1.0)
            new = (self.w_n * var + 5.0 * self.inv_mass) / (self.w_n + 5.0)
            # keep each chain's step in position units: eps sqrt(inverse mass) unchanged
            self.eps = torch.where(ends, self.eps * (self.inv_mass / new).sqrt(), self.eps)
            self.inv_mass = torch.where(ends, new, self.inv_mass)
            self.da.restart(ends, self.eps)
            for name in ("w_n", "w_mean", "w_m2"):
                setattr(self, name, torch.where(ends, 0.0, getattr(self, name)))
        last = m & (it == self.warmup - 1)
        self.eps = torch.where(last, self.da.final(), self.eps)


def nuts_1d(potential: Callable[[Tensor], Tensor], init: Tensor, warmup: int, draws: int,
            seed: int = 0, max_tree_depth: int = 8, target_accept: float = 0.8,
            extend: bool = False, jitter: float = 0.0, progress: bool = False,
            desc: str = "NUTS") -> BatchedNutsResult:
    """Run ``init.numel()`` independent NUTS chains, one per entry of ``init``.

    ``potential`` maps positions (C,) to energies (C,) = -log density per chain, each
    entry depending only on its own position (so the gradient of the sum is every chain's
    own). Warmup adapts each chain's step size (dual averaging towards ``target_accept``)
    and inverse mass (Stan's windows; each estimate shrunk towards the previous one by
    5 / (n + 5), relative because a posterior of mu can be 100 times narrower than 1;
    after each window the step is rescaled to keep its length in position units, where
    Stan searches afresh). The same seed gives the same draws.

    ``extend``: every chain keeps drawing until the slowest chain has its ``draws``, and
    ``draws`` of its draws, evenly spaced over all of them, are kept. The run costs the
    same calls (they go by the slowest chain), and a chain with cheap trees gets up to
    several times the iterations: thinned, most of their effective sample size. When a
    chain stops depends on the slowest chain's trees, not on its own states (the slowest
    itself stops at ``draws``, as without ``extend``).

    ``jitter``: Stan's step-size jitter, each iteration's step the adapted one times a
    uniform factor in [1 - jitter, 1 + jitter] (0: none, and no random draw for it, so the
    draws are those without the option). Off by default, since it was not a reliable cure
    for a chain stuck at a steep tail: on the reference block holding such a chain (a
    continuous-friction run, 1 of 1,600 chains stuck for 224 iterations) 0.5 freed it (tail
    ESS 298 -> 4,835) at 2 % more calls, but on a Gaussian with a soft wall 20 times
    narrower than it, 1,600 chains, one chain was stuck for more than 100 iterations without
    jitter, three with 0.5, one with 0.75 and none with 0.9 (at 1.7 times the calls).
    """
    from tqdm.auto import tqdm

    if warmup < 1 or draws < 1 or max_tree_depth < 1 or not 0 < target_accept < 1:
        raise ValueError("warmup, draws, max_tree_depth >= 1 and 0 < target_accept < 1")
    if not 0 <= jitter < 1:
        raise ValueError(f"jitter must be in [0, 1), got {jitter}")
    gen = torch.Generator().manual_seed(int(seed))
    pot = _Potential(potential)
    q = init.detach().clone().reshape(-1)
    u, g = pot(q)
    if not torch.isfinite(u).all():
        raise ValueError("the potential is not finite at some chains' starts")
    eps = _find_step_size(pot, q, u, g, torch.ones_like(q), gen, torch.ones_like(q))
    chains = _Chains(pot, q, u, g, eps, gen, warmup, draws, max_tree_depth, target_accept,
                     extend, jitter)
    total = warmup + draws
    with tqdm(total=total, desc=desc, disable=not progress) as bar:
        while not chains.done():
            chains.tick()
            low = int(chains.it.min())
            if low > bar.n:
                bar.update(low - bar.n)
    samples, depths, n = chains.kept()
    return BatchedNutsResult(samples, chains.eps, chains.inv_mass, chains.divergences,
                             depths, chains.accept_sum / n.to(q.dtype), pot.calls, n)
