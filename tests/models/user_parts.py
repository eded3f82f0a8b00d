"""Parts a user writes in a notebook or module and registers by name (used by
test_user_parts: trained, saved, and rebuilt in a fresh process from the recorded import
path)."""

from __future__ import annotations

from dataclasses import dataclass

import pyro.distributions as dist
import torch
from torch import nn

from models import register_decoder, register_prior


@register_decoder("user-linear")
class LinearDecoder(nn.Module):
    """force = mu * Fz * tanh(gain * slip), a learnable constant scale."""

    def __init__(self, gain: float = 10.0, noise: float = 150.0) -> None:
        super().__init__()
        self.a = nn.Parameter(torch.tensor([gain, -gain]))
        self.log_s = nn.Parameter(torch.log(torch.tensor([noise, noise])))

    def forward(self, mu: torch.Tensor, inputs: torch.Tensor):
        loc = mu[..., None] * inputs[..., 2:3] * torch.tanh(self.a * inputs[..., :2])
        return loc, torch.exp(self.log_s).expand(loc.shape)


@register_prior("user-normal")
@dataclass(frozen=True)
class ShiftedNormalPrior:
    """mu ~ Normal(loc, scale); labelled rows N(mu_GT, sigma(state)^2)."""

    loc: float = 0.5
    scale: float = 0.4

    @property
    def support(self) -> tuple[float, float]:
        return (-float("inf"), float("inf"))

    @property
    def gaussian_params(self) -> tuple[float, float]:
        return (self.loc, self.scale)

    def distribution(self, inputs, mu_label=None, sigma=None) -> dist.Distribution:
        n = inputs.shape[0]
        loc = torch.full((n,), self.loc, dtype=inputs.dtype)
        scale = torch.full((n,), self.scale, dtype=inputs.dtype)
        if mu_label is not None:
            lab = torch.isfinite(mu_label)
            loc = torch.where(lab, torch.nan_to_num(mu_label), loc)
            scale = torch.where(lab, sigma(inputs), scale)
        return dist.Normal(loc, scale)
