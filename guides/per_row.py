"""A non-amortized guide: one Normal per data row (to measure the amortization gap)."""

from __future__ import annotations

import pyro
import pyro.distributions as dist
import torch
import torch.nn.functional as F
from pyro.nn import PyroModule
from torch import Tensor, nn

from rfe_pyro.data.schema import MU_LOC, MU_SCALE

__all__ = ["PerRowGuide"]


class _Table(nn.Module):
    def __init__(self, num_rows: int, loc: float | Tensor, scale: float | Tensor) -> None:
        super().__init__()
        loc_t = torch.as_tensor(loc, dtype=torch.float32).expand(num_rows).clone()
        scale_t = torch.as_tensor(scale, dtype=torch.float32).expand(num_rows).clone()
        self.loc = nn.Parameter(loc_t)
        # inverse softplus, so that the initial scale is `scale`
        self.raw_scale = nn.Parameter(scale_t.expm1().log())


class PerRowGuide(PyroModule):
    """q(mu_i) = Normal(loc_i, scale_i), free parameters for each of ``num_rows`` rows.

    Rows are addressed by ``index`` (the plate's subsample), so minibatches work.
    ``forward(inputs, obs=None, *, mu_label=None, index=None, num_data=None)``.
    """

    def __init__(self, num_rows: int, init_loc: float | Tensor = MU_LOC,
                 init_scale: float | Tensor = MU_SCALE) -> None:
        super().__init__()
        if num_rows < 1:
            raise ValueError("PerRowGuide needs num_rows >= 1")
        self.table = _Table(num_rows, init_loc, init_scale)
        self.num_rows = num_rows

    def posterior(self, inputs: Tensor, obs: Tensor | None = None, *,
                  index: Tensor | None = None,
                  mu_label: Tensor | None = None) -> dist.Distribution:
        """q(mu_i) of the rows ``index`` (``obs`` and ``mu_label`` unused: per-row)."""
        idx = torch.arange(inputs.shape[0]) if index is None else index
        if int(idx.max()) >= self.num_rows:
            raise IndexError(f"row index {int(idx.max())} beyond the guide's {self.num_rows}")
        return dist.Normal(self.table.loc[idx], F.softplus(self.table.raw_scale[idx]) + 1e-6)

    def forward(self, inputs: Tensor, obs: Tensor | None = None, *,
                mu_label: Tensor | None = None, index: Tensor | None = None,
                num_data: int | None = None) -> Tensor:
        n = inputs.shape[0]
        idx = torch.arange(n) if index is None else index
        with pyro.settings.context(module_local_params=True), pyro.plate(
                "data", num_data or n, subsample=idx):
            return pyro.sample("mu", self.posterior(inputs, obs, index=idx))
