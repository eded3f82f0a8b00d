"""The learned mixture prior: it fits the labels' friction distribution (and so puts less
mass than the fixed Normal on frictions the labels never show), its label fit moves no
posterior, and a run with it trains, saves and reloads."""

from __future__ import annotations

import pytest
import torch

from models import MixturePrior, NormalPrior


def _fit(mu: torch.Tensor, components: int = 5, steps: int = 600) -> MixturePrior:
    prior = MixturePrior(components)
    x = torch.zeros(len(mu), 3)
    opt = torch.optim.Adam(prior.parameters(), lr=2e-2)
    for _ in range(steps):
        opt.zero_grad()
        (-prior.label_log_prob(x, mu).mean()).backward()
        opt.step()
    return prior


def _mean_log_density(prior, mu: torch.Tensor) -> float:
    with torch.no_grad():
        return float(prior.distribution(torch.zeros(len(mu), 3)).log_prob(mu).mean())


def test_fitted_to_uniform_labels_it_beats_the_fixed_normal_and_keeps_off_other_frictions(
) -> None:
    g = torch.Generator().manual_seed(0)
    train, test = (0.1 + 0.9 * torch.rand(4000, generator=g) for _ in range(2))
    prior = _fit(train)
    # uniform(0.1, 1.0) has log density 0.105; N(0.55, 0.3) reaches -0.04 on it
    assert _mean_log_density(prior, test) > _mean_log_density(NormalPrior(), test) + 0.06
    with torch.no_grad():
        p = prior.distribution(torch.zeros(1, 3))
        outside = float(p.cdf(torch.tensor([0.1])) + 1 - p.cdf(torch.tensor([1.0])))
    assert outside < 0.06  # the fixed Normal: 0.13


def test_fitted_to_normal_labels_it_gains_nothing_over_that_normal() -> None:
    # the other way: where the fixed Normal is the truth, the fit is no better than it
    g = torch.Generator().manual_seed(1)
    train, test = (0.55 + 0.3 * torch.randn(4000, generator=g) for _ in range(2))
    prior = _fit(train)
    gain = _mean_log_density(prior, test) - _mean_log_density(NormalPrior(), test)
    assert abs(gain) < 0.02


def test_labelled_rows_get_the_informative_prior_and_unlabelled_the_mixture() -> None:
    prior = MixturePrior(3)
    x = torch.zeros(4, 3)
    labels = torch.tensor([0.3, float("nan"), 0.8, float("nan")])
    d = prior.distribution(x, labels)
    with torch.no_grad():
        lp = d.log_prob(torch.tensor([0.3, 0.3, 0.8, 0.8]))
        base = prior.distribution(x).log_prob(torch.tensor([0.3, 0.3, 0.8, 0.8]))
    assert lp[0] > base[0] + 1 and lp[2] > base[2] + 1  # sigma(0) = 0.3 is narrower
    assert torch.equal(lp[[1, 3]], base[[1, 3]])
    assert torch.equal(prior.label_log_prob(x, labels)[[1, 3]], torch.zeros(2))


def test_mixture_prior_arguments_are_checked() -> None:
    with pytest.raises(ValueError, match="components"):
        MixturePrior(0)
    with pytest.raises(ValueError, match="min_scale"):
        MixturePrior(3, min_scale=0.5)


def test_a_cut_run_with_the_mixture_prior_saves_reloads_and_refuses_the_label_update(
        small_dataset, tmp_path, capsys) -> None:
    import rfe_pyro
    from rfe_pyro.cli import main

    out = tmp_path / "run"
    assert main(["train", "--recipe", "paper",
                 str(small_dataset), "--out", str(out), "--steps", "120", "--cut",
                 "--labelled-fraction", "1", "--label-sigma", "0.005,0.005",
                 "--supervised-weight", "0", "--prior", "mixture:components=3",
                 "--paper-guide", "--guide", "mixture", "--guide-fit", "simulated",
                 "--no-baseline", "--quiet"]) == 0
    run = rfe_pyro.load_run(out)
    assert isinstance(run.model.prior, MixturePrior)
    start = MixturePrior(3)
    assert not torch.allclose(run.model.prior.locs, start.locs)  # fitted to the labels
    again = rfe_pyro.load_run(out)
    assert torch.equal(again.model.prior.locs, run.model.prior.locs)
    capsys.readouterr()
    assert main(["train", "--recipe", "paper",
                 str(small_dataset), "--out", str(tmp_path / "no"), "--steps", "10",
                 "--prior", "mixture", "--no-baseline", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "--paper-guide" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "no").exists()
