"""The objectives' values: Pyro's ELBOs and the per-row bounds by name, one minibatch's loss
(joint or under the cut) and the deterministic validation losses early stopping watches."""

from __future__ import annotations

import torch
from pyro.infer import Trace_ELBO, TraceMeanField_ELBO
from torch import Tensor

from rfe_pyro.data.tensors import TireData
from rfe_pyro.inference.objectives import PerRowIWAE, PerRowRWS

__all__ = ["make_elbo", "VAL_NODES", "validation_loss", "labelled_validation_loss",
           "cut_validation_loss", "labelled_log_q", "svi_loss", "cut_step"]


def make_elbo(name: str, num_particles: int = 1):
    """The objective by name: 'trace' (Pyro's Trace_ELBO), 'meanfield' (TraceMeanField_ELBO,
    analytic KL), 'iwae' (the importance-weighted bound per row,
    :class:`~rfe_pyro.inference.objectives.PerRowIWAE`; it needs num_particles > 1 to differ from
    the ELBO) or 'rws' (reweighted wake-sleep with per-row weights,
    :class:`~rfe_pyro.inference.objectives.PerRowRWS`: the guide trained on the mass-covering KL;
    needs num_particles > 1). Each has ``differentiable_loss(model, guide, inputs, obs, ...)``."""
    if name == "rws":
        return PerRowRWS(num_particles)
    if name == "iwae":
        return PerRowIWAE(num_particles)
    cls = {"trace": Trace_ELBO, "meanfield": TraceMeanField_ELBO}[name]
    return cls(num_particles=num_particles, vectorize_particles=num_particles > 1,
               max_plate_nesting=1)


#: quantile levels of the deterministic validation objective: the expectation over q of the
#: 1-D friction by the midpoint rule in probability (any family with an icdf)
VAL_NODES = 32


def validation_loss(model, guide, data: TireData, nodes: int = VAL_NODES,
                    mu_label: Tensor | None = None, supervised_weight: float = 0.0) -> float:
    """The training objective on held-out rows, per row, deterministic: -E_q[log p(F, mu) -
    log q(mu)] by ``nodes`` quantile nodes of each row's q (its icdf at (k + 0.5) / nodes),
    with labelled rows (``mu_label`` finite) under their informative prior and label-updated
    q, plus ``supervised_weight`` times the labelled term -log q(mu_GT | F), as in training.
    Unlike a one-particle Monte Carlo ELBO (noise about 0.015 nats/row on 20k rows) it has no
    sampling noise, and unlike the unlabelled ELBO alone it does not rise while the objective
    being trained still falls (measured on the small dataset: best at step 750, then up)."""
    taus = (torch.arange(nodes, dtype=torch.float64) + 0.5) / nodes
    elbo, sup, n_lab = 0.0, 0.0, 0
    with torch.no_grad():
        for i in range(0, len(data), 4096):
            d = data.subset(torch.arange(i, min(i + 4096, len(data))))
            idx = torch.arange(i, i + len(d))
            lab = None if mu_label is None else mu_label[idx]
            q = guide.posterior(d.inputs, d.obs, index=idx, mu_label=lab)
            mu = q.icdf(taus[:, None].to(d.inputs.dtype).expand(-1, len(d)))
            lj = model.log_joint(mu, d.inputs, d.obs, lab)
            elbo += float((lj - q.log_prob(mu)).mean(0).sum())
            if supervised_weight > 0 and lab is not None:
                total, count = labelled_log_q(guide, d.inputs, d.obs, idx, lab)
                sup, n_lab = sup + float(total), n_lab + count
    loss = -elbo / len(data)
    if n_lab:
        loss -= supervised_weight * sup / n_lab
    return loss


def labelled_log_q(guide, inputs: Tensor, obs: Tensor, index: Tensor, mu_label: Tensor,
                   ) -> tuple[Tensor, int]:
    """(sum of log q(mu_GT | F) over the labelled rows, their number): Kingma et al.'s
    labelled term, for training and validation alike."""
    lab = torch.isfinite(mu_label)
    if not bool(lab.any()):
        return torch.zeros(()), 0
    q = guide.posterior(inputs[lab], obs[lab], index=index[lab])
    return q.log_prob(mu_label[lab]).sum(), int(lab.sum())


def svi_loss(elbo, model, guide, data: TireData, mu_label: Tensor, idx: Tensor,
             supervised_weight: float) -> Tensor:
    n = len(data)
    loss = elbo.differentiable_loss(model, guide, data.inputs[idx], data.obs[idx],
                                    mu_label=mu_label[idx], index=idx, num_data=n) / n
    if supervised_weight > 0:
        total, count = labelled_log_q(guide, data.inputs[idx], data.obs[idx], idx,
                                       mu_label[idx])
        if count:
            loss = loss - supervised_weight * total / count
    return loss


def cut_step(elbo, model, guide, data: TireData, mu_label: Tensor, hidden: Tensor,
             idx: Tensor, supervised_weight: float, guide_term: bool = True) -> Tensor:
    """One backward pass of the cut objective; returns its value (per row, as the joint).

    The model's term is the labelled rows' objective (their share of the minibatch); the
    guide's term is the unlabelled ELBO of every row of the minibatch, its labels hidden
    (``hidden``: all NaN, like ``mu_label``), whose gradient goes to the guide's parameters
    only. ``guide_term`` False leaves that term out (a refit follows: ``warm_start``)."""
    lab = torch.isfinite(mu_label[idx])
    share = float(lab.float().mean())
    guide_params = [p for p in guide.parameters() if p.requires_grad]
    loss = torch.zeros(())
    grads: tuple = (None,) * len(guide_params)
    if guide_term:
        guide_loss = svi_loss(elbo, model, guide, data, hidden, idx, 0.0)
        grads = torch.autograd.grad(guide_loss, guide_params, allow_unused=True)
        loss = guide_loss.detach()
    if share > 0:
        lab_idx = idx[lab]
        model_loss = share * svi_loss(elbo, model, guide, data, mu_label, lab_idx,
                                       supervised_weight)
        model_loss.backward()
        loss = loss + model_loss.detach()
    for p, g in zip(guide_params, grads, strict=True):
        if g is not None:
            p.grad = g if p.grad is None else p.grad + g
    return loss


def labelled_validation_loss(model, guide, data: TireData, mu_label: Tensor,
                             supervised_weight: float = 0.0) -> float:
    """The labelled held-out rows' objective alone (deterministic): under the cut, what the
    tire model learns from."""
    lab = torch.isfinite(mu_label)
    if not bool(lab.any()):
        raise ValueError("validate_on 'labelled' needs labelled validation rows")
    return validation_loss(model, guide, data.subset(torch.nonzero(lab).squeeze(1)),
                           mu_label=mu_label[lab], supervised_weight=supervised_weight)


def cut_validation_loss(model, guide, data: TireData, mu_label: Tensor,
                        supervised_weight: float = 0.0) -> float:
    """The cut objective on held-out rows, deterministic: the labelled rows' objective
    (weighted by their share) plus every row's unlabelled -ELBO."""
    lab = torch.isfinite(mu_label)
    loss = validation_loss(model, guide, data)
    if bool(lab.any()):
        loss += float(lab.float().mean()) * validation_loss(
            model, guide, data.subset(torch.nonzero(lab).squeeze(1)), mu_label=mu_label[lab],
            supervised_weight=supervised_weight)
    return loss
