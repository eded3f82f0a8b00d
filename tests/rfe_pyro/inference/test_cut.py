"""Cut feedback: unlabelled rows train the guide only; the model learns from labelled rows."""

from __future__ import annotations

import copy
import dataclasses
import functools

import pyro
import pytest
import torch

from guides import GuideSpec, build_guide
from models import ModelSpec, build_model
from rfe_pyro.inference.losses import cut_step, make_elbo, svi_loss
from rfe_pyro.inference.svi import fit
from rfe_pyro.inference.train_config import TrainConfig
from rfe_pyro.nets import Normalizer
from tests.helpers import synthetic


def _parts(data, decoder: str = "mlp"):
    norm = Normalizer(2).fit(data.inputs, data.obs)
    model = build_model(ModelSpec(decoder=decoder), norm)
    guide = build_guide(GuideSpec(), norm, model.prior, model.label_sigma)
    return model, guide


def _grads(module) -> list[torch.Tensor | None]:
    return [None if p.grad is None else p.grad.clone() for p in module.parameters()]


def test_unlabelled_rows_move_the_guide_but_not_the_model() -> None:
    data = synthetic(512)
    model, guide = _parts(data)
    unlabelled = torch.full((len(data),), float("nan"))
    cut_step(make_elbo("meanfield"), model, guide, data, unlabelled, unlabelled,
              torch.arange(256), 0.0)
    assert all(g is None for g in _grads(model))
    assert any(g is not None and g.abs().sum() > 0 for g in _grads(guide))


def test_the_model_gradient_is_the_labelled_objective_alone() -> None:
    data = synthetic(512)
    model, guide = _parts(data)
    mu_label = torch.where(torch.arange(len(data)) % 2 == 0, data.mu, float("nan"))
    idx = torch.arange(256)
    elbo = make_elbo("meanfield")
    pyro.set_rng_seed(3)
    cut_step(elbo, model, guide, data, mu_label, torch.full_like(mu_label, float("nan")), idx,
              1.0)
    cut = _grads(model)
    model.zero_grad(set_to_none=True)
    guide.zero_grad(set_to_none=True)
    # the same draws: the guide's term first (its draws), then the labelled rows' objective
    pyro.set_rng_seed(3)
    svi_loss(elbo, model, guide, data, torch.full_like(mu_label, float("nan")), idx, 0.0)
    lab = idx[torch.isfinite(mu_label[idx])]
    (0.5 * svi_loss(elbo, model, guide, data, mu_label, lab, 1.0)).backward()
    for a, b in zip(cut, _grads(model), strict=True):
        assert a is not None and torch.allclose(a, b, atol=1e-6)
    # without the cut the unlabelled rows reach the model: the gradients differ
    model.zero_grad(set_to_none=True)
    pyro.set_rng_seed(3)
    svi_loss(elbo, model, guide, data, mu_label, idx, 1.0).backward()
    assert any(not torch.allclose(a, b, atol=1e-6) for a, b in zip(cut, _grads(model), strict=True))


def test_cut_needs_labelled_rows() -> None:
    with pytest.raises(ValueError, match="cut needs labelled rows"):
        TrainConfig(cut=True, labelled_fraction=0.0)


def test_a_cut_fit_learns_and_records_its_validation() -> None:
    data = synthetic(4000, runs=10)
    model, guide = _parts(data)
    before = [p.detach().clone() for p in model.parameters()]
    res = fit(model, guide, data, TrainConfig(steps=400, batch_size=256, lr=3e-3, val_every=100,
                                              progress=False, cut=True))
    assert res.val_loss0 is not None and min(res.val_loss) < res.val_loss0
    assert any(not torch.equal(a, p) for a, p in zip(before, model.parameters(), strict=True))


def test_the_training_grid_is_the_exact_posterior() -> None:
    from rfe_pyro.inference.objectives import grid_posterior
    from rfe_pyro.references.nuts import quadrature_posterior

    data = synthetic(300)
    model, _ = _parts(data)
    nodes, w = grid_posterior(model, data.inputs, data.obs)
    assert torch.allclose(w.sum(0), torch.ones(len(data)), atol=1e-5)
    mean = (w * nodes).sum(0)
    sd = (w * (nodes - mean) ** 2).sum(0).sqrt()
    ref = quadrature_posterior(model, data)
    assert (abs(mean.numpy() - ref.mean) / ref.sd).max() < 1e-3
    assert abs(sd.numpy() / ref.sd - 1).max() < 1e-3


def test_the_exact_fit_brings_the_guide_to_its_models_posterior() -> None:
    from rfe_pyro.inference.objectives import ExactPosteriorFit, grid_posterior

    data = synthetic(500)
    norm = Normalizer(2).fit(data.inputs, data.obs)
    model = build_model(ModelSpec(decoder="brush"), norm)  # physical, narrow at high slip
    # a wider encoder than the paper's (20, 100): measured median error 0.08 vs 0.16 sd
    guide = build_guide(GuideSpec(hidden=(64, 64)), norm, model.prior, model.label_sigma)
    nodes, w = grid_posterior(model, data.inputs, data.obs)
    mean = (w * nodes).sum(0)
    sd = (w * (nodes - mean) ** 2).sum(0).sqrt()

    def gaps() -> tuple[float, float]:
        with torch.no_grad():
            q = guide.posterior(data.inputs, data.obs)
        return (float(((q.mean - mean).abs() / sd).median()),
                float((q.stddev / sd).median()))

    before = gaps()
    fit_ = ExactPosteriorFit()
    opt = torch.optim.Adam(guide.parameters(), lr=3e-3)
    for _ in range(1500):
        opt.zero_grad()
        fit_.cross_entropy(guide, data.inputs, data.obs, nodes, w).backward()
        opt.step()
    dm, ratio = gaps()
    assert before[0] > 0.3  # the untrained guide is not the posterior (the test can fail)
    assert dm < 0.1 and 0.95 < ratio < 1.05
    assert all(p.grad is None for p in model.parameters())  # the model is not trained


@pytest.mark.parametrize("refit", ["exact", "simulated"])
def test_a_guide_refit_needs_the_cut(refit: str) -> None:
    with pytest.raises(ValueError, match="needs cut"):
        TrainConfig(guide_fit=refit)
    assert TrainConfig(cut=True, guide_fit=refit, validate_on="labelled").guide_fit == refit
    with pytest.raises(ValueError, match="guide_fit must be"):
        TrainConfig(cut=True, guide_fit="kl")


def _cut_fit_gap(guide_fit: str) -> tuple[dict, float]:
    """A short cut fit; (its guide refit's history, the median |mean - exact mean| / exact sd
    of its guide against its own model's posterior)."""
    from rfe_pyro.inference.objectives import grid_posterior

    torch.manual_seed(0)
    data = synthetic(3000, runs=10)
    model, guide = _parts(data, "brush")
    res = fit(model, guide, data, TrainConfig(steps=300, batch_size=256, lr=3e-3, val_every=50,
                                              progress=False, cut=True, guide_fit=guide_fit))
    nodes, w = grid_posterior(model, data.inputs, data.obs)
    with torch.no_grad():
        q = guide.posterior(data.inputs, data.obs)
    mean = (w * nodes).sum(0)
    sd = (w * (nodes - mean) ** 2).sum(0).sqrt()
    return res.guide_fit, float(((q.mean - mean).abs() / sd).median())


def test_the_exact_guide_fit_brings_a_cut_fits_guide_nearer_its_models_posterior() -> None:
    history, gap_exact = _cut_fit_gap("exact")
    assert history["val_loss"] and min(history["val_loss"]) < history["val_loss0"]
    none, gap_elbo = _cut_fit_gap("elbo")
    assert none == {}
    # measured: 0.37 vs 0.60 exact sd after 300 steps (0.24 vs 0.32 after 1,500)
    assert gap_exact < 0.8 * gap_elbo


def test_the_simulated_guide_fit_brings_a_cut_fits_guide_nearer_its_models_posterior() -> None:
    history, gap_simulated = _cut_fit_gap("simulated")
    assert "draws from the model" in history["objective"]
    assert history["val_loss"] and min(history["val_loss"]) < history["val_loss0"]
    _, gap_elbo = _cut_fit_gap("elbo")
    # measured: 0.42 vs 0.60 exact sd after 300 steps
    assert gap_simulated < 0.8 * gap_elbo


def test_rfe_train_cut_with_the_exact_guide_fit(small_dataset, tmp_path, capsys) -> None:
    import json

    from rfe_pyro import load_run
    from rfe_pyro.cli import main

    out = tmp_path / "run"
    assert main(["train", "--recipe", "paper",
                 str(small_dataset), "--out", str(out), "--steps", "200", "--cut",
                 "--guide-fit", "exact", "--label-sigma", "0.005,0.005",
                 "--supervised-weight", "0", "--no-baseline", "--quiet"]) == 0
    assert "refitted to its model's exact posterior" in capsys.readouterr().out
    h = json.loads((out / "history.json").read_text())
    assert h["guide_fit"]["val_loss"] and h["guide_fit"]["steps_run"] > 0
    cfg = load_run(out).config["train"]
    assert cfg["cut"] and cfg["guide_fit"] == "exact"


def test_rfe_train_with_the_simulated_guide_fit_and_its_own_guide_size(small_dataset, tmp_path,
                                                                       capsys) -> None:
    import json

    from rfe_pyro import load_run
    from rfe_pyro.cli import main

    out = tmp_path / "run"
    assert main(["train", "--recipe", "paper",
                 str(small_dataset), "--out", str(out), "--steps", "200", "--cut",
                 "--guide-fit", "simulated", "--guide-hidden", "16", "16", "16",
                 "--label-sigma", "0.005,0.005", "--supervised-weight", "0", "--no-baseline",
                 "--guide-steps", "120", "--quiet"]) == 0
    assert "exact posterior on draws from its model" in capsys.readouterr().out
    h = json.loads((out / "history.json").read_text())
    # the refit's own budget: 120 steps, validated at its end; the model's 200 apart
    assert h["guide_fit"]["steps_run"] == 120 and h["guide_fit"]["val_steps"] == [120]
    assert h["steps_run"] == 200 and "draws" in h["guide_fit"]["objective"]
    run = load_run(out)
    assert run.config["guide"]["hidden"] == [16, 16, 16]
    assert run.config["model"]["hidden"] == [20, 100]
    assert main(["train", "--recipe", "paper",
                 str(small_dataset), "--out", str(tmp_path / "bad"), "--steps", "5",
                 "--guide-hidden", "0", "--no-baseline", "--quiet"]) == 2
    assert "--guide-hidden" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_validating_on_the_labelled_rows_watches_the_model_only() -> None:
    from rfe_pyro.inference.losses import (
        cut_validation_loss,
        labelled_validation_loss,
        validation_loss,
    )

    with pytest.raises(ValueError, match="validate_on 'labelled'"):
        TrainConfig(cut=True, validate_on="labelled")
    data = synthetic(1000, runs=4)
    model, guide = _parts(data)
    mu_label = torch.where(torch.arange(len(data)) % 2 == 0, data.mu, float("nan"))
    lab = torch.nonzero(torch.isfinite(mu_label)).squeeze(1)
    got = labelled_validation_loss(model, guide, data, mu_label)
    assert got == validation_loss(model, guide, data.subset(lab), mu_label=mu_label[lab])
    assert got != cut_validation_loss(model, guide, data, mu_label)
    with pytest.raises(ValueError, match="labelled validation rows"):
        labelled_validation_loss(model, guide, data, torch.full_like(mu_label, float("nan")))
    # a cut fit with the exact refit that validates on them learns
    res = fit(model, guide, data, TrainConfig(steps=200, batch_size=256, lr=3e-3, val_every=50,
                                              progress=False, cut=True, guide_fit="exact",
                                              validate_on="labelled", val_fraction=0.25))
    assert res.val_loss and min(res.val_loss) < res.val_loss0


@pytest.mark.parametrize("refit", ["exact", "simulated"])
def test_a_refit_that_worsens_the_held_out_rows_is_an_error_not_a_result(refit: str) -> None:
    from rfe_pyro.inference.refit import fit_guide
    from rfe_pyro.inference.train_config import TrainingError

    data = synthetic(1200, runs=6)
    model, guide = _parts(data)
    train, val = data.split_runs(0.3, seed=0)
    # a learning rate far too high: one step throws the guide off its start
    config = TrainConfig(steps=2, batch_size=256, lr=5.0, val_every=1, patience=1,
                         progress=False, cut=True, guide_fit=refit)
    with pytest.raises(TrainingError, match="did not improve the held-out rows"):
        fit_guide(model, guide, train, val, config)


def test_the_refits_budget_is_its_own_or_the_models() -> None:
    assert TrainConfig(cut=True, guide_fit="simulated", guide_steps=7).guide_steps == 7
    assert TrainConfig().guide_steps is None  # steps
    with pytest.raises(ValueError, match="guide_steps must be >= 1"):
        TrainConfig(cut=True, guide_fit="simulated", guide_steps=0)


def test_without_the_warm_start_the_guide_learns_from_the_labelled_rows_only() -> None:
    data = synthetic(512)
    model, guide = _parts(data)
    mu_label = torch.where(torch.arange(len(data)) % 2 == 0, data.mu, float("nan"))
    hidden = torch.full_like(mu_label, float("nan"))
    idx = torch.arange(256)
    elbo = make_elbo("meanfield")
    pyro.set_rng_seed(3)
    value = cut_step(elbo, model, guide, data, mu_label, hidden, idx, 0.0, guide_term=False)
    cold = _grads(guide), _grads(model)
    model.zero_grad(set_to_none=True)
    guide.zero_grad(set_to_none=True)
    pyro.set_rng_seed(3)
    lab = idx[torch.isfinite(mu_label[idx])]
    alone = 0.5 * svi_loss(elbo, model, guide, data, mu_label, lab, 0.0)
    alone.backward()
    # the value and every gradient are the labelled rows' objective's, on the same draws
    assert torch.allclose(value, alone.detach())
    for a, b in zip([*cold[0], *cold[1]], [*_grads(guide), *_grads(model)], strict=True):
        assert (a is None) == (b is None) and (a is None or torch.allclose(a, b, atol=1e-6))
    # with the guide's term the guide's gradients differ (it adds every row's ELBO)
    model.zero_grad(set_to_none=True)
    guide.zero_grad(set_to_none=True)
    cut_step(elbo, model, guide, data, mu_label, hidden, idx, 0.0)
    assert any(a is not None and not torch.allclose(a, b, atol=1e-6)
               for a, b in zip(_grads(guide), cold[0], strict=True))


def test_no_warm_start_needs_the_labelled_validation() -> None:
    with pytest.raises(ValueError, match="warm_start False .* validate_on 'labelled'"):
        TrainConfig(cut=True, guide_fit="simulated", warm_start=False)
    assert not TrainConfig(cut=True, guide_fit="simulated", validate_on="labelled",
                           warm_start=False).warm_start


def test_a_fit_without_the_warm_start_learns_and_its_refit_improves() -> None:
    data = synthetic(1000, runs=4)
    model, guide = _parts(data)
    res = fit(model, guide, data, TrainConfig(
        steps=200, batch_size=256, lr=3e-3, val_every=50, progress=False, cut=True,
        guide_fit="simulated", validate_on="labelled", val_fraction=0.25, warm_start=False))
    assert res.val_loss and min(res.val_loss) < res.val_loss0
    assert min(res.guide_fit["val_loss"]) < res.guide_fit["val_loss0"]


def test_guide_states_need_the_simulated_refit() -> None:
    base = dict(cut=True, validate_on="labelled")
    assert TrainConfig(**base, guide_fit="simulated", guide_states="recombined")
    with pytest.raises(ValueError, match="needs guide_fit 'simulated'"):
        TrainConfig(**base, guide_fit="exact", guide_states="recombined")
    with pytest.raises(ValueError, match="guide_states must be one of rows, recombined"):
        TrainConfig(**base, guide_fit="simulated", guide_states="box")
    with pytest.raises(ValueError, match="guide_states 'mirrored' needs guide_fit"):
        TrainConfig(**base, guide_fit="exact", guide_states="mirrored")


def test_recombined_states_mix_the_columns_of_the_batch() -> None:
    from rfe_pyro.inference.objectives import SimulatedPosteriorFit

    torch.manual_seed(0)
    x = torch.zeros(400, 3)
    x[:200, 0] = torch.rand(200) + 0.1  # pure longitudinal slip
    x[200:, 1] = torch.rand(200) + 0.1  # pure lateral slip
    x[:, 2] = torch.arange(400.0)
    y = SimulatedPosteriorFit.recombined(x)
    assert y.shape == x.shape and torch.equal(y[:200], x[:200])
    for j in range(3):  # every value comes from the same column of the batch
        assert torch.isin(y[200:, j], x[:, j]).all()
    both = (y[200:, 0] != 0) & (y[200:, 1] != 0)
    assert 0.15 < both.float().mean() < 0.35  # combined slip, about a quarter of the draws
    assert torch.equal(SimulatedPosteriorFit.recombined(x, share=0.0), x)
    assert (y[200:, :2] >= 0).all()  # without mirror the signs stay the rows'


def test_mirrored_states_give_the_recombined_slips_both_signs() -> None:
    from rfe_pyro.inference.objectives import SimulatedPosteriorFit

    torch.manual_seed(0)
    x = torch.rand(2000, 3) + 0.1  # every slip positive
    y = SimulatedPosteriorFit.recombined(x, mirror=True)
    assert torch.equal(y[:1000], x[:1000])
    for j in (0, 1):
        assert torch.isin(y[1000:, j].abs(), x[:, j]).all()  # the column's magnitudes
        assert 0.4 < (y[1000:, j] < 0).float().mean() < 0.6  # each sign about half
    assert torch.isin(y[1000:, 2], x[:, 2]).all() and (y[:, 2] > 0).all()  # loads keep theirs


#: the brush model of :func:`_combined_slip_gap`: the cut fit, then the refit on draws
_STATES_FIT = TrainConfig(steps=800, batch_size=256, lr=3e-3, val_every=50, progress=False,
                          cut=True, guide_fit="simulated")


def _until_the_refit(model, guide, train, config: TrainConfig) -> dict:
    """``fit`` up to its guide refit, which it does not run: what the refit would get (the
    model's state, the starts, the split rows) and the random streams there. The first phase
    does not read the refit's settings, so a refit from here (:func:`_refit_from`) is, bit for
    bit, the refit of a whole fit with those settings, and one first phase serves several."""
    from rfe_pyro.inference import svi

    there = {}

    def stop_at_the_refit(model, guide, data, val, config, starts, workers):
        there.update(model=copy.deepcopy(model.state_dict()), starts=copy.deepcopy(starts),
                     data=data, val=val, streams=pyro.util.get_rng_state())
        return {}

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(svi, "fit_guide", stop_at_the_refit)
        fit(model, guide, train, config)
    assert there, "fit did not reach its refit"
    return there


def _refit_from(model, guide, there: dict, config: TrainConfig) -> dict:
    """The guide refit of a whole fit with ``config``, from :func:`_until_the_refit`."""
    from rfe_pyro.inference.refit import fit_guide

    model.load_state_dict(there["model"])
    pyro.util.set_rng_state(there["streams"])
    return fit_guide(model, guide, there["data"], there["val"], config, there["starts"])


@functools.cache  # per dataset: the guide states change the refit alone
def _first_phase(one_sided: bool, pure_slip: bool) -> tuple:
    """The model and guide of :func:`_combined_slip_gap` as ``fit`` leaves them for the
    refit, and what the refit gets."""
    torch.manual_seed(0)
    train = synthetic(3000, runs=10, pure_slip=pure_slip, one_sided=one_sided)
    model, guide = _parts(train, "brush")
    return model, guide, _until_the_refit(model, guide, train, _STATES_FIT)


@functools.cache  # deterministic (seeded inside): "rows" is the baseline of three tests
def _combined_slip_gap(states: str, one_sided: bool = False, pure_slip: bool = True,
                       other_sign: bool = False) -> float:
    """Median |mean - exact mean| / exact sd at combined-slip rows of a guide refitted on draws
    at the pure-slip training rows' states (or recombined, mirrored or envelope ones) of a
    brush model; ``one_sided``: the training slips all positive; ``other_sign``: scored only
    at the test rows with a slip below -0.02."""
    from rfe_pyro.inference.objectives import grid_posterior

    model, guide, there = _first_phase(one_sided, pure_slip)
    _refit_from(model, guide, there, dataclasses.replace(_STATES_FIT, guide_states=states))
    test = synthetic(1000, seed=7)
    nodes, w = grid_posterior(model, test.inputs, test.obs)
    with torch.no_grad():
        q = guide.posterior(test.inputs, test.obs)
    mean = (w * nodes).sum(0)
    sd = (w * (nodes - mean) ** 2).sum(0).sqrt()
    err = (q.mean - mean).abs() / sd
    return float((err[(test.inputs[:, :2] < -0.02).any(1)] if other_sign else err).median())


@pytest.mark.xdist_group("rows_refit")  # one worker fits the rows' baseline once
def test_recombined_states_carry_the_refit_to_states_the_rows_lack() -> None:
    # measured: 0.70 sd against 2.41 here; on three seeds of the first version of this setup
    # (the pure-slip forces' noise drawn apart): 0.72 / 0.67 / 0.70 against 2.27 / 0.87 / 0.94
    assert _combined_slip_gap("recombined") < 0.8 * _combined_slip_gap("rows")


def test_mirrored_states_carry_the_refit_to_slips_of_the_other_sign() -> None:
    # measured: 1.94 sd against 5.72 (recombined) and 5.70 (the rows' states) on the 293 test
    # rows with a slip below -0.02; on every test row 0.44 / 0.45 / 0.45
    one_way = dict(one_sided=True, pure_slip=False, other_sign=True)
    assert _combined_slip_gap("mirrored", **one_way) < 0.5 * _combined_slip_gap("recombined",
                                                                               **one_way)


def test_the_envelope_draws_every_slip_combination_within_the_rows_range() -> None:
    from rfe_pyro.inference.objectives import StateEnvelope

    torch.manual_seed(0)
    rows = synthetic(3000, pure_slip=True, one_sided=True).inputs
    env = StateEnvelope(rows)
    x = env.sample(20000)
    for j in (0, 1):
        assert x[:, j].abs().max() <= rows[:, j].abs().max() * (1 + 1e-5)
        assert 0.45 < (x[:, j] < 0).float().mean() < 0.55  # both signs, where the rows had one
    assert rows[:, 2].min() <= x[:, 2].min() and x[:, 2].max() <= rows[:, 2].max()
    big = (x[:, :2].abs() > 0.02).all(1)  # combined slip: no row has it, 4.7 % of the draws
    assert not (rows[:, :2].abs() > 0.02).all(1).any() and big.float().mean() > 0.03
    y = env.replace(rows[:1000])
    assert torch.equal(y[:500], rows[:500]) and not torch.isin(y[500:, 2], rows[:, 2]).any()


@pytest.mark.xdist_group("rows_refit")  # one worker fits the rows' baseline once
def test_envelope_states_carry_the_refit_to_states_the_rows_lack() -> None:
    # measured: 0.73 sd against 2.41 here (recombined: 0.70)
    assert _combined_slip_gap("envelope") < 0.8 * _combined_slip_gap("rows")


@pytest.mark.xdist_group("rows_refit")  # one worker fits the rows' baseline once
def test_adaptive_envelope_states_carry_the_refit_to_states_the_rows_lack() -> None:
    # the envelope drawn half where the guide's KL is largest still reaches combined slip
    assert _combined_slip_gap("adaptive") < 0.8 * _combined_slip_gap("rows")


def test_the_reverse_kl_needs_the_simulated_refit() -> None:
    base = dict(cut=True, validate_on="labelled")
    assert TrainConfig(**base, guide_fit="simulated", reverse_kl=1.0).reverse_kl == 1.0
    with pytest.raises(ValueError, match="reverse_kl .* needs guide_fit 'simulated'"):
        TrainConfig(**base, guide_fit="exact", reverse_kl=1.0)
    for bad in (-0.5, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="reverse_kl must be a finite"):
            TrainConfig(**base, guide_fit="simulated", reverse_kl=bad)


def test_the_mode_seeking_term_is_the_kl_to_the_exact_posterior_less_the_evidence() -> None:
    import numpy as np

    from rfe_pyro.inference.objectives import SimulatedPosteriorFit, prior_span
    from rfe_pyro.references import diagnostics as D

    data = synthetic(12)
    norm = Normalizer(2).fit(data.inputs, data.obs)
    model = build_model(ModelSpec(), norm)  # smooth posteriors the grid resolves
    # any q with rsample: Normals across the friction range, some far from p
    q = pyro.distributions.Normal(torch.linspace(0.2, 1.2, len(data)), 0.1)
    with torch.no_grad():
        term = SimulatedPosteriorFit.mode_seeking(model, q, data.inputs, data.obs, 40000)
        lo, hi = prior_span(model.prior, 9.0)
        grid = torch.linspace(lo, hi, 8001, dtype=data.inputs.dtype)[:, None]
        lj = model.log_joint(grid.expand(-1, len(data)), data.inputs, data.obs)
        log_z = torch.logsumexp(lj + np.log((hi - lo) / 8000), 0)  # log p(F) per row
        density = torch.exp(lj - log_z).T.double().numpy()
        log_q = q.log_prob(grid.expand(-1, len(data))).T.double().numpy()
    kl = D.kl_q_p_grid(log_q, grid[:, 0].double().numpy(), density)
    assert kl.max() > 1.0  # an untrained q: the KL is not trivially 0
    np.testing.assert_allclose((term + log_z).double().numpy(), kl, rtol=0.05, atol=0.02)
    # the other sign, or q's entropy left out, is far off: the comparison can fail
    assert np.abs((-term + log_z).double().numpy() - kl).max() > 1.0


def test_the_reverse_term_trains_the_guide_and_not_the_frozen_model() -> None:
    from rfe_pyro.inference.objectives import SimulatedPosteriorFit
    from rfe_pyro.nets import frozen

    data = synthetic(256)
    model, guide = _parts(data)
    grads = []
    for weight in (0.0, 1.0):
        guide.zero_grad()
        torch.manual_seed(0)
        with frozen(model):
            SimulatedPosteriorFit.loss(model, guide, data.inputs, weight).backward()
        grads.append(_grads(guide))
        assert all(p.grad is None for p in model.parameters())
    assert all(p.requires_grad for p in model.parameters())  # restored after the block
    assert any(not torch.allclose(a, b) for a, b in zip(*grads, strict=True))


#: the refit of :func:`_refit_kl`: the KL both ways, or (reverse_kl 0) the mass-covering one
_KL_FIT = TrainConfig(steps=500, batch_size=256, lr=3e-3, val_every=50, progress=False,
                      cut=True, labelled_fraction=1.0, supervised_weight=0.0,
                      validate_on="labelled", guide_fit="simulated", warm_start=False)


@functools.cache  # the two refits compared start from one first phase
def _kl_first_phase() -> tuple:
    torch.manual_seed(1)
    train = synthetic(3000, runs=10)
    norm = Normalizer(2).fit(train.inputs, train.obs)
    model = build_model(ModelSpec(decoder="brush"), norm)
    guide = build_guide(GuideSpec(guide="mixture", hidden=(64, 64)), norm, model.prior,
                        model.label_sigma)
    return model, guide, _until_the_refit(model, guide, train, _KL_FIT)


def _refit_kl(reverse_kl: float) -> float:
    """Mean KL(q || exact) on 400 test rows of a mixture guide refitted on draws from a brush
    model (whose full sliding puts a steep edge in the exact posterior)."""
    import numpy as np

    from rfe_pyro.references import diagnostics as D
    from rfe_pyro.references.compare import _log_q_grid
    from rfe_pyro.references.nuts import quadrature_posterior

    model, guide, there = _kl_first_phase()
    refit = _refit_from(model, guide, there, dataclasses.replace(_KL_FIT,
                                                                 reverse_kl=reverse_kl))
    assert ("KL(q || p)" in refit["objective"]) == (reverse_kl > 0)
    test = synthetic(400, seed=7)
    exact = quadrature_posterior(model, test)
    with torch.no_grad():
        q = guide.posterior(test.inputs, test.obs)
    return float(D.kl_q_p_grid(_log_q_grid(q, exact.grid), exact.grid,
                               exact.density.astype(np.float64)).mean())


def test_the_refit_by_the_kl_both_ways_leaves_less_mass_where_the_posterior_has_none() -> None:
    # measured: 0.84 against 2.85 nats here; seeds 0 and 2: 0.43 / 1.66 (800 steps), 0.75 /
    # 2.73, while the median |mean - exact mean| / sd rose 0.26-0.34 -> 0.32-0.48
    assert _refit_kl(1.0) < 0.5 * _refit_kl(0.0)


def test_the_envelope_reaches_the_held_out_runs_states_on_the_rows_scales() -> None:
    from rfe_pyro.inference.objectives import StateEnvelope

    torch.manual_seed(0)
    rows = synthetic(3000, pure_slip=True).inputs
    wide = rows[:50].clone()
    wide[:, 1] = 0.45  # a held-out run at a slip angle no training row reaches
    wide[0, 2] = rows[:, 2].max() + 500.0
    alone, both = StateEnvelope(rows), StateEnvelope(rows, wide)
    assert torch.equal(both.scale, alone.scale)  # the networks' scales: the rows'
    assert both.t_max[0] == alone.t_max[0] and both.t_max[1] > alone.t_max[1]
    assert both.fz == (alone.fz[0], float(wide[0, 2]))
    x = both.sample(20000)
    assert x[:, 1].abs().max() > rows[:, 1].abs().max() and x[:, 1].abs().max() <= 0.45 + 1e-5
    assert torch.equal(StateEnvelope(rows, rows[:10]).t_max, alone.t_max)  # inside: the same


def test_the_refit_and_its_check_draw_over_the_held_out_runs_states_too(monkeypatch) -> None:
    from rfe_pyro.inference import envelope_check, refit
    from rfe_pyro.inference.objectives import StateEnvelope
    from rfe_pyro.inference.refit import fit_guide

    made: list[tuple[torch.Tensor, torch.Tensor | None]] = []

    class Recorded(StateEnvelope):
        def __init__(self, inputs, held_out=None) -> None:
            made.append((inputs, held_out))
            super().__init__(inputs, held_out)

    monkeypatch.setattr(refit, "StateEnvelope", Recorded)
    monkeypatch.setattr(envelope_check, "StateEnvelope", Recorded)
    torch.manual_seed(0)
    data = synthetic(600, runs=6)
    train, val = data.split_runs(0.34, seed=0)
    model, guide = _parts(train, "brush")
    out = fit_guide(model, guide, train, val, TrainConfig(
        steps=20, val_every=10, batch_size=64, progress=False, cut=True,
        guide_fit="simulated", guide_states="envelope"))
    assert len(made) == 2  # the refit's draws, then the check's
    for inputs, held_out in made:
        assert torch.equal(inputs, train.inputs) and torch.equal(held_out, val.inputs)
    assert out["envelope_check"]["draws"] > 0
