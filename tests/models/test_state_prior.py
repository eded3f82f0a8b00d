"""The learned prior p(mu | state): it learns what the state says (and nothing where it says
nothing), its label fit moves no posterior, labelled rows' guides divide out each row's own
prior, and a run with it saves and reloads."""

from __future__ import annotations

import pyro.poutine as poutine
import pytest
import torch

from guides.amortized import LabelUpdate
from models import LabelSigma, ModelSpec, build_model
from rfe_pyro.nets import Normalizer
from tests.helpers import synthetic


def _fit_prior(mu: torch.Tensor, steps: int = 400):
    data = synthetic(len(mu))
    norm = Normalizer(2).fit(data.inputs, data.obs)
    prior = build_model(ModelSpec(prior="state"), norm).prior
    opt = torch.optim.Adam(prior.parameters(), lr=1e-2)
    for _ in range(steps):
        opt.zero_grad()
        (-prior.label_log_prob(data.inputs, mu).mean()).backward()
        opt.step()
    with torch.no_grad():
        return data, *prior.gaussian_kernel(data.inputs)


def test_state_prior_learns_a_friction_the_load_reveals() -> None:
    data = synthetic(8000)
    mu = 0.1 + 0.9 * (data.inputs[:, 2] - 2500) / 5000 + 0.03 * torch.randn(8000)
    _, loc, scale = _fit_prior(mu)
    assert torch.corrcoef(torch.stack([loc, mu]))[0, 1] > 0.95
    assert float(scale.median()) < 0.08


def test_state_prior_stays_the_population_where_the_state_says_nothing() -> None:
    mu = 0.1 + 0.9 * torch.rand(8000)  # independent of the state
    _, loc, scale = _fit_prior(mu)
    assert float(loc.std()) < 0.05 and abs(float(loc.mean()) - 0.55) < 0.03
    assert 0.2 < float(scale.median()) < 0.32  # uniform(0.1, 1.0) has sd 0.26


def test_label_fit_is_a_factor_constant_in_mu() -> None:
    data = synthetic(64)
    norm = Normalizer(2).fit(data.inputs, data.obs)
    model = build_model(ModelSpec(prior="state"), norm)
    labels = torch.where(torch.arange(64) % 2 == 0, data.mu, torch.nan)

    @torch.no_grad()
    def total(mu: torch.Tensor) -> torch.Tensor:
        tr = poutine.trace(poutine.condition(model, {"mu": mu})).get_trace(
            data.inputs, data.obs, mu_label=labels)
        tr.compute_log_prob()
        return sum(s["log_prob_sum"] for s in tr.nodes.values() if s["type"] == "sample"), tr

    a, tr = total(data.mu)
    b, _ = total(data.mu + 0.1)
    fit = tr.nodes["mu_label_fit"]["log_prob_sum"]
    assert float(fit) != 0.0
    joint = model.log_joint
    # the trace's total differs from log_joint by the fit only, the same for every mu
    with torch.no_grad():
        assert torch.allclose(a - joint(data.mu, data.inputs, data.obs, labels).sum(), fit,
                              atol=1e-3)
        assert torch.allclose(b - joint(data.mu + 0.1, data.inputs, data.obs, labels).sum(),
                              fit, atol=1e-3)


def test_label_update_divides_out_each_rows_prior() -> None:
    n = 5
    inputs = torch.zeros(n, 3)
    p_loc, p_scale = torch.linspace(0.3, 0.9, n), torch.linspace(0.1, 0.3, n)
    l_loc, l_scale = torch.full((n,), 0.6), torch.full((n,), 0.15)  # force likelihood
    sigma = LabelSigma()
    # the encoder's q = prior x likelihood (Gaussian product), per row
    s = (1 / p_scale**2 + 1 / l_scale**2).rsqrt()
    m = s**2 * (p_loc / p_scale**2 + l_loc / l_scale**2)
    y = torch.full((n,), 0.5)
    sig = sigma(inputs)
    want_s = (1 / l_scale**2 + 1 / sig**2).rsqrt()
    want_m = want_s**2 * (l_loc / l_scale**2 + y / sig**2)
    per_row = LabelUpdate(0.55, 0.3, sigma, lambda x: (p_loc, p_scale))
    loc, scale = per_row(m, s, inputs, y)
    assert torch.allclose(loc, want_m, atol=1e-6) and torch.allclose(scale, want_s, atol=1e-6)
    constant = LabelUpdate(0.55, 0.3, sigma)  # ignores that the prior varies with the state
    loc_c, _ = constant(m, s, inputs, y)
    assert not torch.allclose(loc_c, want_m, atol=1e-3)


def test_state_prior_run_saves_and_reloads(small_dataset, tmp_path) -> None:
    import rfe_pyro
    from rfe_pyro.cli import main
    from rfe_pyro.data.io import load_table
    from rfe_pyro.data.tensors import TireData

    out = tmp_path / "run"
    assert main(["train", "--recipe", "paper",
                 str(small_dataset), "--out", str(out), "--steps", "60",
                 "--batch-size", "256", "--prior", "state:hidden=[16]", "--no-baseline",
                 "--quiet"]) == 0
    run = rfe_pyro.load_run(out)
    assert len(run.model.prior.net) == 3  # one hidden layer, as asked
    data = TireData.from_frame(load_table(small_dataset / "test.parquet"), ("Fx", "Fy"))
    with torch.no_grad():
        loc, _ = run.model.prior.gaussian_kernel(data.inputs)
        again = rfe_pyro.load_run(out).model.prior.gaussian_kernel(data.inputs)[0]
    assert torch.equal(loc, again) and float(loc.std()) > 0  # trained, not the start


def _mixing_prior(n: int = 6000):
    """A StatePrior with population_mix whose p(mu | state) learned the load's friction."""
    data = synthetic(n)
    norm = Normalizer(2).fit(data.inputs, data.obs)
    prior = build_model(ModelSpec(prior="state", prior_args={"population_mix": True}),
                        norm).prior
    mu = 0.1 + 0.9 * (data.inputs[:, 2] - 2500) / 5000 + 0.03 * torch.randn(n)
    opt = torch.optim.Adam(prior.parameters(), lr=1e-2)
    for _ in range(400):
        opt.zero_grad()
        (-prior.label_log_prob(data.inputs, mu).mean()).backward()
        opt.step()
    with torch.no_grad():
        loc, scale = prior.state_kernel(data.inputs)
    return prior, data, loc, scale


def test_population_weight_is_found_on_held_out_labels_and_is_zero_when_none_is_needed(
        ) -> None:
    prior, data, loc, scale = _mixing_prior()
    g = torch.Generator().manual_seed(3)
    own = loc + scale * torch.randn(len(loc), generator=g)  # labels the state prior predicts
    assert prior.calibrate(data.inputs, own)["population_weight"] < 0.02
    pop = 0.55 + 0.3 * torch.randn(len(loc), generator=g)
    mixed = torch.where(torch.rand(len(loc), generator=g) < 0.2, pop, own)
    res = prior.calibrate(data.inputs, mixed)
    assert abs(res["population_weight"] - 0.2) < 0.03
    assert res["held_out_nll"] < res["held_out_nll_state_only"]
    assert float(prior.population_weight) == res["population_weight"]
    half = torch.where(torch.arange(len(loc)) % 2 == 0, mixed, torch.nan)  # unlabelled: NaN
    assert prior.calibrate(data.inputs, half)["rows"] == (len(loc) + 1) // 2


def test_population_mix_is_the_prior_of_unlabelled_rows_and_leaves_labelled_ones() -> None:
    prior, data, loc, scale = _mixing_prior(200)
    prior.population_weight.fill_(0.25)
    mu = torch.linspace(-0.2, 1.3, 200)
    labels = torch.where(torch.arange(200) % 2 == 0, data.mu, torch.nan)
    with torch.no_grad():
        got = prior.distribution(data.inputs, labels).log_prob(mu)
    want = torch.logaddexp(torch.log(torch.tensor(0.75)) + torch.distributions.Normal(
        loc, scale).log_prob(mu), torch.log(torch.tensor(0.25)) + torch.distributions.Normal(
        0.55, 0.3).log_prob(mu))
    informative = torch.distributions.Normal(data.mu, LabelSigma()(data.inputs)).log_prob(mu)
    odd = torch.arange(200) % 2 == 1
    assert torch.allclose(got[odd], want[odd], atol=1e-5)
    assert torch.allclose(got[~odd], informative[~odd], atol=1e-5)


def test_population_mix_label_update_is_exact_before_calibration_and_refused_after(
        ) -> None:
    import pytest

    from guides import GuideSpec, build_guide

    prior, data, loc, scale = _mixing_prior(64)
    guide = build_guide(GuideSpec(), prior.normalizer, prior, LabelSigma())
    assert guide.label_update is not None
    mu = torch.linspace(0.0, 1.2, 64)
    with torch.no_grad():  # w = 0: the prior is the Normal the update divides out
        got = prior.distribution(data.inputs).log_prob(mu)
        k_loc, k_scale = prior.gaussian_kernel(data.inputs)
    assert torch.allclose(got, torch.distributions.Normal(loc, scale).log_prob(mu))
    assert torch.equal(k_loc, loc) and torch.equal(k_scale, scale)
    prior.population_weight.fill_(0.1)
    with pytest.raises(ValueError, match="not Gaussian"):
        prior.gaussian_kernel(data.inputs)
    with pytest.raises(ValueError, match="population_mix"):
        build_model(ModelSpec(prior="state", prior_args={"population_mix": "yes"}),
                    prior.normalizer)


def test_population_mix_without_a_guide_refit_is_refused_before_anything_is_written(
        small_dataset, tmp_path, capsys) -> None:
    from rfe_pyro.cli import main

    out = tmp_path / "run"
    assert main(["train", "--recipe", "paper",
                 str(small_dataset), "--out", str(out), "--steps", "20",
                 "--prior", "state:population_mix=true", "--no-baseline",
                 "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--guide-fit simulated" in err[0]
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("fit", ["held_out", "cross_fit", "cross_fit_maneuvers", "auto"])
def test_population_mix_run_fits_the_weight_and_reloads_it(small_dataset, tmp_path, fit,
                                                           capsys) -> None:
    import json

    import rfe_pyro
    from rfe_pyro.cli import main
    from rfe_pyro.data.io import load_table
    from rfe_pyro.data.tensors import TireData
    from rfe_pyro.inference.svi import recalibrate_prior
    from rfe_pyro.inference.train_config import TrainConfig

    out = tmp_path / "run"
    assert main(["train", "--recipe", "paper",
                 str(small_dataset), "--out", str(out), "--steps", "40",
                 "--batch-size", "256", "--cut", "--labelled-fraction", "1",
                 "--guide-fit", "simulated", "--prior",
                 f"state:hidden=[16],population_mix=true,population_fit={fit}",
                 "--no-baseline"]) == 0
    cal = json.loads((out / "history.json").read_text())["prior_calibration"]
    run = rfe_pyro.load_run(out)
    # auto: the small dataset holds out fewer runs than a cross-fit has folds
    assert cal["rows"] > 0 and 0 < cal["population_weight"] < 1
    assert cal["fit"] == (fit if fit != "auto" else "cross_fit")
    assert float(run.model.prior.population_weight) == cal["population_weight"]
    assert run.model.prior.population_fit == fit
    said = capsys.readouterr().out
    # fitted again as training fitted it (what benchmarks/population_fit.py relies on): the
    # same weight, and the other fit without changing the prior's own
    train = TireData.from_frame(load_table(small_dataset / "train.parquet"), ("Fx", "Fy"))
    config = TrainConfig(**run.config["train"])
    hist = json.loads((out / "history.json").read_text())
    steps, lrs = hist["best_step"], hist["lr"]
    assert recalibrate_prior(run.model, train, config, steps, checked_lrs=lrs)[
        "population_weight"] == cal["population_weight"]
    other = "held_out" if fit != "held_out" else "cross_fit"
    assert recalibrate_prior(run.model, train, config, steps, other, lrs)["fit"] == other
    assert run.model.prior.population_fit == fit
    if fit == "auto":
        assert cal["rule"].endswith("held-out runs, fewer than 10") and cal["rule"] in said
    elif fit == "cross_fit":  # every training run's labels, out of fold
        runs = len(torch.unique(train.run_id))
        assert cal["folds"] == min(10, runs) and cal["groups"] == runs
        assert cal["grouped_by"] == "runs" and "folds of runs" in said
    elif fit == "cross_fit_maneuvers":  # one maneuver out at a time
        maneuvers = len(torch.unique(train.maneuver))
        assert cal["folds"] == cal["groups"] == maneuvers > 1
        assert cal["grouped_by"] == "maneuvers" and "folds of maneuvers" in said
    else:
        assert f"the held-out runs' labels ({cal['rows']:,} rows)" in said


def test_population_fit_is_validated() -> None:
    import pytest

    norm = Normalizer(2)
    with pytest.raises(ValueError, match="population_fit must be one of"):
        build_model(ModelSpec(prior="state", prior_args={
            "population_mix": True, "population_fit": "crossfit"}), norm)
    with pytest.raises(ValueError, match="needs population_mix=true"):
        build_model(ModelSpec(prior="state", prior_args={"population_fit": "cross_fit"}), norm)
    with pytest.raises(ValueError, match="fold_rates must be one of"):
        build_model(ModelSpec(prior="state", prior_args={
            "population_mix": True, "population_fit": "cross_fit", "fold_rates": "last"}), norm)
    with pytest.raises(ValueError, match="needs population_fit=cross_fit"):
        build_model(ModelSpec(prior="state", prior_args={
            "population_mix": True, "fold_rates": "schedule"}), norm)
    prior, data, loc, scale = _mixing_prior(64)
    with pytest.raises(ValueError, match="kernel must be"):
        prior.calibrate(data.inputs, data.mu, (loc[:10], scale[:10]))
    with pytest.raises(ValueError, match="a cross-fit fold diverged"):
        prior.calibrate(data.inputs, data.mu, (torch.full_like(loc, torch.nan), scale))


def test_restarted_prior_starts_at_the_population_and_leaves_the_stream() -> None:
    prior, data, loc, scale = _mixing_prior(256)
    prior.population_weight.fill_(0.25)
    state = torch.get_rng_state()
    a, b = prior.restarted(5), prior.restarted(5)
    assert torch.equal(torch.get_rng_state(), state)
    assert float(a.population_weight) == 0 and float(prior.population_weight) == 0.25
    with torch.no_grad():
        a_loc, a_scale = a.state_kernel(data.inputs)
    assert torch.allclose(a_loc, torch.full_like(a_loc, 0.55))
    assert torch.allclose(a_scale, torch.full_like(a_scale, 0.3))
    assert torch.equal(prior.state_kernel(data.inputs)[0], loc)  # the original untouched
    first = [p for n, p in a.net.named_parameters() if n == "0.weight"][0]
    assert torch.equal(first, [p for n, p in b.net.named_parameters() if n == "0.weight"][0])
    assert not torch.equal(first, prior.restarted(6).net[0].weight)


def test_maneuver_folds_without_maneuver_names_are_refused_in_one_line(
        small_dataset, tmp_path, capsys) -> None:
    from rfe_pyro.cli import main
    from rfe_pyro.data.io import load_table

    table = tmp_path / "no_names.parquet"
    load_table(small_dataset / "train.parquet").drop(columns="maneuver").to_parquet(table)
    out = tmp_path / "run"
    assert main(["train", "--recipe", "paper", str(table), "--out", str(out), "--steps", "20",
                 "--cut", "--labelled-fraction", "1", "--guide-fit", "simulated", "--prior",
                 "state:population_mix=true,population_fit=cross_fit_maneuvers",
                 "--no-baseline", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "has no maneuver column" in err[0] and "cross_fit" in err[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["no_names.parquet"]
