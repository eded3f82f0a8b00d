"""The guide's refit to its frozen model's exact posterior (the cut fit's second phase): from
one start or several, one after another or side by side in spawned processes, the start
with the lowest held-out objective kept."""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Sequence

import torch
from torch import Tensor, nn
from tqdm.auto import tqdm

from rfe_pyro.data.tensors import TireData
from rfe_pyro.inference.batches import Minibatches
from rfe_pyro.inference.convergence import (
    EarlyStopping,
    diverged,
    judge_curve,
    plateau_schedule,
    support_kept,
)
from rfe_pyro.inference.envelope_check import AdaptiveEnvelope, run_envelope_check
from rfe_pyro.inference.losses import VAL_NODES, validation_loss
from rfe_pyro.inference.objectives import (
    ExactPosteriorFit,
    SimulatedPosteriorFit,
    StateEnvelope,
)
from rfe_pyro.inference.train_config import (
    ADAPTIVE_EVERY,
    ADAPTIVE_SEED,
    RESTART_SEED,
    TrainConfig,
    TrainingError,
)
from rfe_pyro.nets import frozen, reinitialized
from rfe_pyro.processes import from_bytes, spawn_pool, spawnable, to_bytes

__all__ = ["fit_guide", "refit_objective", "refit_starts"]


def fit_guide(model: nn.Module, guide: nn.Module, data: TireData, val: TireData | None,
              config: TrainConfig, starts: Sequence[tuple[str, dict]] | None = None,
              workers: int = 1) -> dict:
    """Fit ``guide`` to ``model``'s exact posterior, the model frozen, by the mass-covering
    KL: ``config.guide_fit`` "exact" minimizes the cross-entropy -E_p[log q(mu | F)] over
    the training rows, whose grid posteriors are computed once; "simulated" minimizes
    -log q(mu | F) over fresh draws (mu, F) from the model at the training rows' states
    (:class:`~rfe_pyro.inference.objectives.SimulatedPosteriorFit`), plus ``config.reverse_kl``
    times the mode-seeking KL. Adam with the same schedule and early stopping on the validation
    rows' cross-entropy to their exact posteriors (deterministic) either way, plus the same
    weight times their -ELBO (:func:`~rfe_pyro.inference.losses.validation_loss`); the best
    guide is kept. With ``config.guide_restarts`` > 1 the refit runs once more from each
    re-initialized start (:func:`~rfe_pyro.nets.reinitialized`).

    ``starts``: the named guides (name, state dict) to refit from, in order (by default
    the guide as it is); the re-initialized starts follow, each of the first named guide.
    With more than one start the one with the lowest validation objective is kept, and its
    history gains ``starts`` (each start's name, best validation objective, steps,
    seconds and envelope KL), ``chosen`` (its index) and ``workers``, and its ``seconds``
    are the wall time of all the starts. Every start draws the same random
    stream, so the starts differ only where they start and the kept one is, byte for byte,
    the refit that start alone gives; the stream is left where the kept start left it.
    ``workers`` > 1 runs the starts side by side in that many spawned processes (with this
    process's intra-op threads each), the same bytes as one after another: the starts are
    independent given the stream (a model or guide defined in a notebook's ``__main__``
    runs here). Returns the kept refit's history, with its ``envelope_check``
    (:func:`~rfe_pyro.inference.envelope_check.run_envelope_check`: the guide against its
    model's exact posterior over the envelope of the training and held-out rows' states,
    the stream untouched); raises :class:`~rfe_pyro.inference.train_config.TrainingError` when a
    start does not improve."""
    named = list(starts) if starts is not None else [("given", guide.state_dict())]
    if not named:
        raise ValueError("starts must name at least one guide to refit from")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if len(named) == 1 and config.guide_restarts == 1:
        guide.load_state_dict(named[0][1])
        return _refit(model, guide, data, val, config)
    if val is None:  # the starts are told apart by their held-out objective
        raise ValueError("more than one refit start needs held-out rows (val) to choose one")
    # (name, state, seed of its re-initialization or None); the first named state is copied
    # because the guide's own state dict, which it may be, changes as the first start trains
    initial = copy.deepcopy(named[0][1])
    plan = [(name, state, None) for name, state in named] + [
        (f"re-initialized {k}", initial, config.seed + RESTART_SEED * k)
        for k in range(1, config.guide_restarts)]
    stream = torch.get_rng_state()
    t0 = time.perf_counter()
    workers = min(workers, len(plan))
    if workers > 1 and not spawnable(model, guide):  # pickled only when it would be sent
        workers = 1
    if workers > 1:
        sent = to_bytes((model, guide, data, val, stream))  # tensors as bytes: see to_bytes
        tasks = [(sent, to_bytes(state), seed, config, torch.get_num_threads(), i)
                 for i, (_, state, seed) in enumerate(plan)]
        # each start's bar at its own position: len(plan) lines to pass on an interrupt
        with spawn_pool(workers, lines=len(plan) if config.progress else 0) as pool:
            results = list(pool.map(_start_worker, tasks))
    else:
        results = [_start(model, guide, data, val, config, state, seed, stream)
                   for _, state, seed in plan]
    done = [{"start": name, "best_val": out["best_val"], "steps_run": out["steps_run"],
             "best_step": out["best_step"], "seconds": out["seconds"],
             "envelope_kl": out["envelope_check"]["envelope_kl_mean"]}
            for (name, _, _), (out, _, _) in zip(plan, results, strict=True)]
    kept = min(range(len(done)), key=lambda i: (done[i]["best_val"], i))  # the first of ties
    out, state, after = results[kept]
    guide.load_state_dict(state)
    torch.set_rng_state(after)
    # the wall time (each start's own is in ``starts``): side by side, less than their sum
    return {**out, "starts": done, "chosen": kept, "workers": workers,
            "seconds": time.perf_counter() - t0}


def _start(model: nn.Module, guide: nn.Module, data: TireData, val: TireData,
           config: TrainConfig, state: dict, seed: int | None, stream: Tensor,
           position: int | None = None) -> tuple[dict, dict, Tensor]:
    """One start of a refit from several: ``guide`` from ``state`` (re-initialized under
    ``seed`` if given), the stream set to ``stream``. Returns its history, the refitted
    guide's state (a copy) and the stream where it left it."""
    guide.load_state_dict(state)
    if seed is not None:
        reinitialized(guide, seed)
    torch.set_rng_state(stream)
    out = _refit(model, guide, data, val, config, position)
    return out, copy.deepcopy(guide.state_dict()), torch.get_rng_state()


def _start_worker(task: tuple) -> tuple[dict, dict, Tensor]:
    """:func:`_start` in a spawned process: the model, the guide, its rows and its start
    arrive as bytes (:func:`~rfe_pyro.processes.to_bytes`)."""
    sent, state, seed, config, threads, position = task
    torch.set_num_threads(threads)
    model, guide, data, val, stream = from_bytes(sent)
    state = from_bytes(state)
    return _start(model, guide, data, val, config, state, seed, stream, position)


def refit_starts(start: str, trained: dict, built: dict | None) -> list[tuple[str, dict]]:
    """The named starts of the guide's refit that ``start`` (``TrainConfig.guide_start``)
    asks for, from the guide as the first phase left it and as it was built."""
    return {"trained": [("trained", trained)], "built": [("built", built)],
            "both": [("trained", trained), ("built", built)]}[start]


def refit_objective(model: nn.Module, guide: nn.Module, val: TireData, config: TrainConfig,
                    targets: tuple[Tensor, Tensor] | None = None) -> float:
    """The guide refit's held-out objective (what its early stopping and its starts are
    judged by), nats/row: the cross-entropy to the rows' exact posteriors on their grid
    ``targets`` (:meth:`ExactPosteriorFit.targets`, computed here when not given) plus
    ``config.reverse_kl`` times their -ELBO. Deterministic: no draws."""
    exact = ExactPosteriorFit()
    vt = targets if targets is not None else exact.targets(model, val.inputs, val.obs)
    with torch.no_grad():
        v = float(sum(float(exact.cross_entropy(
            guide, val.inputs[i: i + 4096], val.obs[i: i + 4096], vt[0][:, i: i + 4096],
            vt[1][:, i: i + 4096])) * min(4096, len(val) - i)
            for i in range(0, len(val), 4096)) / len(val))
    # the stopping watches what is trained: with the mode-seeking term, early steps that
    # move q's mass off where p has none raise the cross-entropy while the sum falls
    return v + (config.reverse_kl * validation_loss(model, guide, val)
                if config.reverse_kl else 0.0)  # > 0 only with the simulated refit


def _refit(model: nn.Module, guide: nn.Module, data: TireData, val: TireData | None,
           config: TrainConfig, position: int | None = None) -> dict:
    """One start of :func:`fit_guide` (``position``: its progress bar's line, for starts
    side by side)."""
    exact = ExactPosteriorFit()
    simulated = config.guide_fit == "simulated"
    t0 = time.perf_counter()
    nodes, w = (None, None) if simulated else exact.targets(model, data.inputs, data.obs)
    vt = exact.targets(model, val.inputs, val.obs) if val is not None else None

    def val_loss() -> float:
        return refit_objective(model, guide, val, config, vt)

    opt = torch.optim.Adam([p for p in guide.parameters() if p.requires_grad], lr=config.lr)
    sched = plateau_schedule(opt, config)
    stopper = EarlyStopping(config.patience)
    batches = Minibatches(len(data), config.batch_size, config.seed + 3)
    held_out = val.inputs if val is not None else None  # their states, not their labels
    envelope = (StateEnvelope(data.inputs, held_out) if config.guide_states == "envelope"
                else AdaptiveEnvelope(data.inputs, held_out)
                if config.guide_states == "adaptive" else None)
    out = {"objective": ("-log q on draws from the model (mu from its prior, F from its "
                         "likelihood, at the training rows' states"
                         + ("" if config.guide_states == "rows" else
                            ", half of each batch over the envelope, drawn half evenly and "
                            "half by the guide's KL there" if config.guide_states == "adaptive"
                            else f", half of each batch at {config.guide_states} states") + ")"
                         + (f" + {config.reverse_kl:g} x KL(q || p) by one draw from q"
                            if config.reverse_kl else "")
                         if simulated else
                         "cross-entropy to the model's exact posterior") + ", nats/row",
           "validation": "cross-entropy to the held-out rows' exact posteriors (grid, "
                         f"{exact.coarse} + {exact.fine} nodes)"
                         + (f" + {config.reverse_kl:g} x their -ELBO (KL(q || p) - log p(F), "
                            f"{VAL_NODES} quantile nodes of q)"
                            if config.reverse_kl else "") + ", nats/row",
           "val_steps": [], "val_loss": [],
           "val_loss0": val_loss() if val is not None else None, "stopped_early": False}
    limit = config.guide_steps or config.steps
    bar = tqdm(range(1, limit + 1), desc="guide fit" if position is None
               else f"guide fit {position + 1}", disable=not config.progress, mininterval=0.5,
               position=position)
    step = 0
    with support_kept(lambda: step, config.lr), frozen(model):
        for step in bar:
            idx = next(batches)
            if simulated:
                states = data.inputs[idx]
                if envelope is not None:
                    if config.guide_states == "adaptive" and (step == 1
                                                              or step % ADAPTIVE_EVERY == 0):
                        envelope.refresh(model, guide, ADAPTIVE_SEED + step)
                    states = envelope.replace(states)
                elif config.guide_states != "rows":
                    states = SimulatedPosteriorFit.recombined(
                        states, mirror=config.guide_states == "mirrored")
                loss = SimulatedPosteriorFit.loss(model, guide, states, config.reverse_kl)
            else:
                loss = exact.cross_entropy(guide, data.inputs[idx], data.obs[idx], nodes[:, idx],
                                           w[:, idx], index=idx)
            if not math.isfinite(loss.item()):
                raise diverged(step, "the guide's refit objective", loss.item(), config.lr)
            opt.zero_grad()
            loss.backward()
            opt.step()
            if val is not None and (step % config.val_every == 0 or step == limit):
                v = val_loss()
                out["val_steps"].append(step)
                out["val_loss"].append(v)
                sched.step(v)
                bar.set_postfix(val=f"{v:.4f}")
                if stopper.update(v, step, lambda: copy.deepcopy(guide.state_dict())):
                    out["stopped_early"] = True
                    break
    bar.close()
    if stopper.best_state is not None:
        if stopper.best >= out["val_loss0"]:
            # measured: on the 10 training runs of the small scale neither refit reached
            # the held-out runs (best -0.25 against -0.39 nats/row before, both refits)
            raise TrainingError("the guide's fit to its model's exact posterior did not "
                                f"improve the held-out rows' cross-entropy ({stopper.best:.6g} "
                                f"vs {out['val_loss0']:.6g} nats/row before it); lower the "
                                "learning rate, raise --patience, or, with few training runs, "
                                "keep --guide-fit elbo")
        guide.load_state_dict(stopper.best_state)
    out.update(steps_run=step, best_step=stopper.best_step or step,
               # the kept guide's objective (gains below min_delta keep an earlier state)
               best_val=stopper.best if stopper.best_state is not None else None,
               seconds=time.perf_counter() - t0)
    # beyond the held-out rows, which the validation sees: over the envelope of the training
    # and held-out rows' states (its own random stream; about a second, not in the seconds)
    out["envelope_check"] = run_envelope_check(model, guide, data.inputs,
                                               held_out=held_out).to_dict()
    if out["val_loss"]:  # judged like the model's fit: a refit cut short is not a result
        out["convergence"] = judge_curve(out["val_loss"], out["val_steps"],
                                         out["stopped_early"], out["best_step"],
                                         config.converged_slope)
    return out
