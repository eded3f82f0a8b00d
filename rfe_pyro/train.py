"""Joint training of a tire model and a friction guide by SVI (paper eqs. 4-6).

The ELBO is Pyro's (``Trace_ELBO``, or ``TraceMeanField_ELBO`` with the KL term analytic as in
the paper), maximized with Adam on minibatches. Model and guide are ``PyroModule``s whose
networks are plain ``torch.nn`` modules, so the optimizer is ``torch.optim.Adam`` over their
parameters and the loss is ``elbo.differentiable_loss``: this is SVI without Pyro's global
param store, so several fitted models coexist and a saved run reloads exactly.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import pyro
import torch
from pyro.infer import Trace_ELBO, TraceMeanField_ELBO
from torch import Tensor, nn
from tqdm.auto import tqdm

from .batch import TireData

__all__ = ["TrainConfig", "FitResult", "fit", "make_elbo", "label_rows", "minibatches",
           "joint_parameters"]


@dataclass(frozen=True)
class TrainConfig:
    """SVI settings. ``steps`` is a maximum: early stopping on the validation ELBO (held-out
    runs, no labels) ends sooner once it has not improved for ``patience`` checks."""

    steps: int = 20000
    batch_size: int = 1024
    lr: float = 1e-3
    elbo: str = "meanfield"
    num_particles: int = 1
    labelled_fraction: float = 0.5
    val_fraction: float = 0.15
    val_every: int = 250
    val_rows: int = 20000
    patience: int = 8
    seed: int = 0
    progress: bool = True
    #: weight of Kingma et al.'s (2014) labelled term: -weight * mean log q(mu_GT | F, state)
    #: on labelled rows, which trains the encoder directly where labels exist (0: off)
    supervised_weight: float = 1.0

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 1 or self.num_particles < 1:
            raise ValueError("steps, batch_size and num_particles must be >= 1")
        if not self.lr > 0:
            raise ValueError("lr must be > 0")
        if self.elbo not in ("trace", "meanfield"):
            raise ValueError(f"elbo must be 'trace' or 'meanfield', got {self.elbo!r}")
        if not 0.0 <= self.labelled_fraction <= 1.0:
            raise ValueError("labelled_fraction must be in [0, 1]")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError("val_fraction must be in [0, 1)")
        if self.supervised_weight < 0:
            raise ValueError("supervised_weight must be >= 0")
        if self.val_every < 1 or self.patience < 1 or self.val_rows < 1:
            raise ValueError("val_every, val_rows and patience must be >= 1")


@dataclass
class FitResult:
    """Loss history (per row, nats) and how training ended."""

    steps: list[int] = field(default_factory=list)
    train_loss: list[float] = field(default_factory=list)
    val_steps: list[int] = field(default_factory=list)
    val_loss: list[float] = field(default_factory=list)
    best_step: int = 0
    stopped_early: bool = False
    seconds: float = 0.0

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def make_elbo(name: str, num_particles: int = 1):
    """Pyro's ELBO by name: 'trace' (Trace_ELBO) or 'meanfield' (analytic KL)."""
    cls = {"trace": Trace_ELBO, "meanfield": TraceMeanField_ELBO}[name]
    return cls(num_particles=num_particles, vectorize_particles=num_particles > 1,
               max_plate_nesting=1)


def label_rows(mu: Tensor, fraction: float, seed: int) -> Tensor:
    """Ground truth on a random ``fraction`` of the rows, NaN on the others."""
    g = torch.Generator().manual_seed(seed)
    keep = torch.rand(mu.shape, generator=g) < fraction
    return torch.where(keep, mu, torch.full_like(mu, float("nan")))


def minibatches(n: int, batch_size: int, generator: torch.Generator) -> Iterator[Tensor]:
    """Endless shuffled index batches (epochs without replacement)."""
    while True:
        perm = torch.randperm(n, generator=generator)
        for i in range(0, n - batch_size + 1 if n >= batch_size else 1, batch_size):
            yield perm[i : i + batch_size]


def joint_parameters(*modules: nn.Module) -> list[nn.Parameter]:
    """Parameters of several modules, each once (they may share a submodule)."""
    seen: dict[int, nn.Parameter] = {}
    for m in modules:
        for p in m.parameters():
            seen.setdefault(id(p), p)
    return list(seen.values())


def _val_loss(elbo, model, guide, data: TireData) -> float:
    with torch.no_grad():
        total = 0.0
        for i in range(0, len(data), 8192):
            d = data.subset(torch.arange(i, min(i + 8192, len(data))))
            total += elbo.loss(model, guide, d.inputs, d.obs)
    return total / len(data)


def fit(model: nn.Module, guide: nn.Module, data: TireData, config: TrainConfig = TrainConfig(),
        val: TireData | None = None) -> FitResult:
    """Train ``model`` and ``guide`` jointly on ``data`` (which must carry ground-truth mu for
    the labelled fraction). Without ``val``, ``config.val_fraction`` of the runs is held out.
    Restores the parameters of the best validation ELBO; returns the history."""
    torch.manual_seed(config.seed)
    pyro.set_rng_seed(config.seed)
    if config.labelled_fraction > 0 and not torch.isfinite(data.mu).any():
        raise ValueError("labelled_fraction > 0 needs ground-truth mu in the training data")
    if val is None and config.val_fraction > 0:
        data, val = data.split_runs(config.val_fraction, seed=config.seed)
    if val is not None and len(val) > config.val_rows:
        g = torch.Generator().manual_seed(config.seed + 1)
        val = val.subset(torch.randperm(len(val), generator=g)[: config.val_rows])
    mu_label = label_rows(data.mu, config.labelled_fraction, config.seed)
    elbo = make_elbo(config.elbo, config.num_particles)
    params = joint_parameters(model, guide)
    opt = torch.optim.Adam(params, lr=config.lr)
    g = torch.Generator().manual_seed(config.seed)
    batches = minibatches(len(data), min(config.batch_size, len(data)), g)
    n = len(data)
    res = FitResult()
    best, best_state, bad = math.inf, None, 0
    t0 = time.perf_counter()
    bar = tqdm(range(1, config.steps + 1), desc="SVI", disable=not config.progress,
               mininterval=0.5)
    running = None
    for step in bar:
        idx = next(batches)
        loss = elbo.differentiable_loss(model, guide, data.inputs[idx], data.obs[idx],
                                        mu_label=mu_label[idx], index=idx, num_data=n) / n
        if config.supervised_weight > 0:
            lab = torch.isfinite(mu_label[idx])
            if lab.any():
                q = guide.posterior(data.inputs[idx][lab], data.obs[idx][lab], idx[lab])
                loss = loss - config.supervised_weight * q.log_prob(mu_label[idx][lab]).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        value = loss.item()
        if not math.isfinite(value):
            raise FloatingPointError(f"ELBO is {value} at step {step}; lower lr or check data")
        running = value if running is None else 0.98 * running + 0.02 * value
        if step % 50 == 0 or step == 1:
            res.steps.append(step)
            res.train_loss.append(running)
            bar.set_postfix(loss=f"{running:.3f}")
        if val is not None and (step % config.val_every == 0 or step == config.steps):
            v = _val_loss(elbo, model, guide, val)
            res.val_steps.append(step)
            res.val_loss.append(v)
            bar.set_postfix(loss=f"{running:.3f}", val=f"{v:.3f}")
            if v < best - 1e-4:
                best, bad, res.best_step = v, 0, step
                best_state = (copy.deepcopy(model.state_dict()), copy.deepcopy(guide.state_dict()))
            else:
                bad += 1
                if bad >= config.patience:
                    res.stopped_early = True
                    break
    bar.close()
    if best_state is not None:
        model.load_state_dict(best_state[0])
        guide.load_state_dict(best_state[1])
    else:
        res.best_step = res.steps[-1] if res.steps else 0
    res.seconds = time.perf_counter() - t0
    return res
