"""Neural building blocks shared by decoders, encoders and the deterministic baseline.

Plain ``torch.nn`` modules: their parameters never enter Pyro's global param store, so that
several models live side by side in a notebook and a reloaded run predicts bit for bit.
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from rfe_pyro.data.schema import FORCE_COLUMNS, STATE_COLUMNS

__all__ = ["MLP", "Normalizer", "reinitialized", "frozen", "STATE_COLUMNS", "FORCE_COLUMNS",
           "ACTIVATIONS", "MAX_HIDDEN", "check_hidden"]
ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU, "silu": nn.SiLU, "elu": nn.ELU}
#: the widest hidden layer taken: 16 times the posterior recipe's 256 (two such layers are
#: 67 M weights, 0.8 GB with Adam's moments); a width of 1e9 had been built until the
#: kernel's OOM killer ended the command (and could have ended another process)
MAX_HIDDEN = 4096


def check_hidden(hidden: tuple[int, ...], what: str) -> None:
    """Refuse hidden sizes (``what``: whose, and the flag) that are empty, below 1 or wider
    than :data:`MAX_HIDDEN`."""
    if not hidden or min(hidden) < 1:
        raise ValueError(f"{what} must be >= 1")
    if max(hidden) > MAX_HIDDEN:
        raise ValueError(f"{what} must be <= {MAX_HIDDEN:,} (a layer of {max(hidden):,} units "
                         "needs more memory than these one-dimensional posteriors can use)")


class MLP(nn.Sequential):
    """Fully connected net: ``in_dim -> hidden... -> out_dim``."""

    def __init__(self, in_dim: int, hidden: Sequence[int], out_dim: int,
                 activation: str = "tanh") -> None:
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got "
                             f"{activation!r}")
        if in_dim < 1 or out_dim < 1 or any(h < 1 for h in hidden):
            raise ValueError(f"layer sizes must be >= 1: {in_dim}, {list(hidden)}, {out_dim}")
        layers: list[nn.Module] = []
        d = in_dim
        for h in hidden:
            layers += [nn.Linear(d, h), ACTIVATIONS[activation]()]
            d = h
        layers.append(nn.Linear(d, out_dim))
        super().__init__(*layers)
        self.out_dim = out_dim


class Normalizer(nn.Module):
    """Feature scaling fitted on training data and stored with the model (as buffers).

    Slips span decades (most samples at tiny slip), so they enter as
    ``asinh(x / s) / c`` with ``s`` the median |x| and ``c`` the std of the transform. Loads
    are standardized. Forces enter as F / Fz (utilized friction), standardized per force.
    """

    def __init__(self, n_forces: int = 2) -> None:
        super().__init__()
        self.register_buffer("slip_s", torch.ones(2))
        self.register_buffer("slip_c", torch.ones(2))
        self.register_buffer("fz_mean", torch.tensor(5000.0))
        self.register_buffer("fz_std", torch.tensor(1500.0))
        self.register_buffer("f_mean", torch.zeros(n_forces))
        self.register_buffer("f_std", torch.full((n_forces,), 0.3))

    @property
    def n_forces(self) -> int:
        return int(self.f_mean.numel())

    @torch.no_grad()
    def fit(self, inputs: Tensor, obs: Tensor) -> Normalizer:
        """Fit on physical ``inputs`` (N, 3) and forces ``obs`` (N, n_forces); returns self."""
        if inputs.ndim != 2 or inputs.shape[1] != 3:
            raise ValueError(f"inputs must be (N, 3) [kappa, alpha, Fz], got {tuple(inputs.shape)}")
        if obs.shape != (inputs.shape[0], self.n_forces):
            raise ValueError(f"obs must be (N, {self.n_forces}), got {tuple(obs.shape)}")
        slips = inputs[:, :2].abs()
        s = slips.median(dim=0).values.clamp(min=1e-5)
        t = torch.asinh(inputs[:, :2] / s)
        self.slip_s.copy_(s)
        self.slip_c.copy_(t.std(dim=0).clamp(min=1e-3))
        fz = inputs[:, 2]
        self.fz_mean.copy_(fz.mean())
        self.fz_std.copy_(fz.std().clamp(min=1.0))
        r = obs / fz[:, None]
        self.f_mean.copy_(r.mean(dim=0))
        self.f_std.copy_(r.std(dim=0).clamp(min=1e-3))
        return self

    def states(self, inputs: Tensor) -> Tensor:
        """(N, 3) physical states -> (N, 3) features."""
        slips = torch.asinh(inputs[..., :2] / self.slip_s) / self.slip_c
        fz = (inputs[..., 2:3] - self.fz_mean) / self.fz_std
        return torch.cat([slips, fz], dim=-1)

    def forces(self, inputs: Tensor, obs: Tensor) -> Tensor:
        """Forces -> standardized utilized friction (F / Fz - mean) / std."""
        return (obs / inputs[..., 2:3] - self.f_mean) / self.f_std

    def encoder_features(self, inputs: Tensor, obs: Tensor) -> Tensor:
        """Features of an estimator of mu from (state, forces): states and utilization."""
        return torch.cat([self.states(inputs), self.forces(inputs, obs)], dim=-1)

    def forces_back(self, inputs: Tensor, z: Tensor) -> Tensor:
        """Inverse of :meth:`forces`: standardized utilization -> force in N (N m)."""
        return (self.f_mean + self.f_std * z) * inputs[..., 2:3]


def reinitialized(module: nn.Module, seed: int) -> nn.Module:
    """``module`` with every linear layer's weights drawn afresh (PyTorch's default
    initialization) under ``seed``, the global random stream left as it was: another start
    of the same network. Other parameters and buffers are kept."""
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        for m in module.modules():
            if isinstance(m, nn.Linear):
                m.reset_parameters()
    return module


@contextlib.contextmanager
def frozen(module: nn.Module):
    """``module``'s parameters without gradients inside the block (a model held fixed while
    a guide is fitted to it: its log density still passes gradients to mu), the ones that
    wanted gradients restored after."""
    params = [p for p in module.parameters() if p.requires_grad]
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p in params:
            p.requires_grad_(True)
