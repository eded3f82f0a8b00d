"""What a training step draws: labelled rows, shuffled minibatches whose position a checkpoint
keeps, and the parameters of the modules trained together."""

from __future__ import annotations

from collections.abc import Iterator

import torch
from torch import Tensor, nn

__all__ = ["label_rows", "Minibatches", "joint_parameters"]


def label_rows(mu: Tensor, fraction: float, seed: int) -> Tensor:
    """Ground truth on a random ``fraction`` of the rows, NaN on the others."""
    g = torch.Generator().manual_seed(seed)
    keep = torch.rand(mu.shape, generator=g) < fraction
    return torch.where(keep, mu, torch.full_like(mu, float("nan")))


class Minibatches:
    """Endless shuffled index batches (epochs without replacement) whose position can be
    saved and restored, so a resumed fit draws the batches an uninterrupted one would."""

    def __init__(self, n: int, batch_size: int, seed: int) -> None:
        self.n, self.batch_size = n, min(batch_size, n)
        self.generator = torch.Generator().manual_seed(seed)
        self.perm: Tensor | None = None
        self.pos = 0

    def __iter__(self) -> Iterator[Tensor]:
        return self

    def __next__(self) -> Tensor:
        if self.perm is None or self.pos + self.batch_size > self.n:
            self.perm = torch.randperm(self.n, generator=self.generator)
            self.pos = 0
        idx = self.perm[self.pos : self.pos + self.batch_size]
        self.pos += self.batch_size
        return idx

    def state_dict(self) -> dict:
        return {"generator": self.generator.get_state(), "perm": self.perm, "pos": self.pos}

    def load_state_dict(self, state: dict) -> None:
        self.generator.set_state(state["generator"])
        self.perm, self.pos = state["perm"], int(state["pos"])


def joint_parameters(*modules: nn.Module) -> list[nn.Parameter]:
    """Parameters of several modules, each once (they may share a submodule)."""
    seen: dict[int, nn.Parameter] = {}
    for m in modules:
        for p in m.parameters():
            seen.setdefault(id(p), p)
    return list(seen.values())
