"""Read-outs of a fitted model and guide: posterior of mu and predictive of the forces."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from rfe_pyro.data.tensors import TireData, rows_per_chunk

__all__ = ["Prediction", "predict", "force_predictive", "force_pit", "posterior_at_truth",
           "posterior_summary", "SUMMARY_COLUMNS"]

#: the columns of :func:`posterior_summary`
SUMMARY_COLUMNS = ("mu_mean", "mu_sd", "mu_q05", "mu_q50", "mu_q95")
#: the levels of :func:`posterior_summary`'s quantiles
_LEVELS = (0.05, 0.5, 0.95)
#: standard Normal quantiles at 5, 50 and 95 %: a Normal q's quantiles without erfinv, which
#: ONNX lacks (equal to its icdf to float precision)
_Z = (-1.6448536269514722, 0.0, 1.6448536269514722)
#: values a guide family works on per quantile it inverts (a mixture's components, a
#: spline's bins), for chunks that fit :data:`~rfe_pyro.data.tensors.CHUNK_BYTES`
_FAMILY_WIDTH = 8


def posterior_summary(q) -> Tensor:
    """(N, 5) [mean, sd, 5 %, 50 %, 95 % quantiles] of each row's q, from the distribution
    itself (any family): a Normal's quantiles by its closed form (so exports need no
    erfinv), a family's own ``quantiles`` where it has them (a fixed number of ops, which a
    traced export runs on any row: the same bits eager and exported), else its icdf."""
    mean = q.mean
    cols = [mean, q.stddev]
    if isinstance(q, torch.distributions.Normal):
        cols += [q.loc + z * q.scale for z in _Z]
    elif hasattr(q, "quantiles"):
        cols += list(q.quantiles(_LEVELS).unbind(0))
    else:
        cols += [q.icdf(torch.full_like(mean, tau)) for tau in _LEVELS]
    return torch.stack(cols, -1)


@dataclass(frozen=True)
class Prediction:
    """Per row: posterior mean and sd of mu; predictive mean and sd of each observed force."""

    mu_loc: np.ndarray
    mu_scale: np.ndarray
    force_loc: np.ndarray  # (N, n_forces)
    force_scale: np.ndarray
    observe: tuple[str, ...]

    def to_frame(self):
        import pandas as pd

        cols = {"mu_loc": self.mu_loc, "mu_scale": self.mu_scale}
        for j, f in enumerate(self.observe):
            cols[f"{f}_loc"] = self.force_loc[:, j]
            cols[f"{f}_scale"] = self.force_scale[:, j]
        return pd.DataFrame(cols)


def force_predictive(model: nn.Module, mu: Tensor, inputs: Tensor) -> tuple[Tensor, Tensor]:
    """Mean and sd of p(F | state) mixing the model's likelihood over friction draws ``mu``
    of shape (K, N) with equal weights (the likelihood is built by the model, once)."""
    lik = model.likelihood_dist(mu, inputs)
    m, v = lik.mean, lik.variance
    mean = m.mean(0)
    var = (v + m * m).mean(0) - mean * mean
    return mean, var.clamp(min=0).sqrt()


@torch.no_grad()
def predict(model: nn.Module, guide: nn.Module, data: TireData, *, mu: Tensor | None = None,
            nodes: int = 32, chunk: int | None = None) -> Prediction:
    """Posterior of mu from the guide, and the forces' predictive.

    The force predictive integrates the likelihood over q(mu | F) at ``nodes`` equal-mass
    quantiles (deterministic, so a reloaded run predicts bit for bit); with ``mu`` given
    (e.g. the ground truth) it is the tire model p(F | mu, state) itself.
    """
    p = (torch.arange(nodes, dtype=data.inputs.dtype) + 0.5) / nodes
    chunk = chunk or rows_per_chunk(nodes * _FAMILY_WIDTH)
    out = {k: [] for k in ("mu_loc", "mu_scale", "f_loc", "f_scale")}
    for i in range(0, len(data), chunk):
        sl = slice(i, i + chunk)
        x, y = data.inputs[sl], data.obs[sl]
        q = guide.posterior(x, y, index=torch.arange(i, i + len(x)))
        out["mu_loc"].append(q.mean)
        out["mu_scale"].append(q.stddev)
        draws = mu[sl][None] if mu is not None else q.icdf(p[:, None].expand(nodes, len(x)))
        fm, fs = force_predictive(model, draws, x)
        out["f_loc"].append(fm)
        out["f_scale"].append(fs)
    cat = {k: torch.cat(v).numpy() for k, v in out.items()}
    return Prediction(cat["mu_loc"], cat["mu_scale"], cat["f_loc"], cat["f_scale"],
                      data.observe)


@torch.no_grad()
def force_pit(model: nn.Module, mu: Tensor, data: TireData, chunk: int = 65536) -> np.ndarray:
    """P(F_j <= F_j,obs | mu, state) per row and force (N, n_forces), under the model's
    likelihood (its CDF; Student-t through scipy, which torch lacks)."""
    out = []
    for i in range(0, len(data), chunk):
        sl = slice(i, i + chunk)
        lik = model.likelihood_dist(mu[sl], data.inputs[sl])
        base = getattr(lik, "base_dist", lik)
        y = data.obs[sl]
        try:
            out.append(base.cdf(y).numpy())
        except NotImplementedError:
            if not isinstance(base, torch.distributions.StudentT):
                raise
            from scipy import special

            t = ((y - base.loc) / base.scale).numpy()
            out.append(special.stdtr(base.df.numpy(), t))
    return np.concatenate(out).astype(np.float64)


@torch.no_grad()
def posterior_at_truth(guide: nn.Module, data: TireData, taus: np.ndarray,
                       chunk: int | None = None) -> dict[str, np.ndarray]:
    """-log q(mu_true), q's CDF at mu_true and q's quantiles at ``taus`` (N, T) per row."""
    t = torch.as_tensor(taus, dtype=data.inputs.dtype)
    chunk = chunk or rows_per_chunk(len(t) * _FAMILY_WIDTH)
    nll, pit, qs = [], [], []
    for i in range(0, len(data), chunk):
        sl = slice(i, i + chunk)
        n = len(data.inputs[sl])
        q = guide.posterior(data.inputs[sl], data.obs[sl], index=torch.arange(i, i + n))
        y = data.mu[sl]
        nll.append(-q.log_prob(y))
        pit.append(q.cdf(y))
        qs.append(q.icdf(t[:, None].expand(len(t), len(y))).T)
    return {"nll": torch.cat(nll).double().numpy(), "pit": torch.cat(pit).double().numpy(),
            "quantiles": torch.cat(qs).double().numpy()}
