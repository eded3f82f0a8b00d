"""Recipes: `rfe train`'s default is the study's best row, each flag replaces one of its
values, and a recipe that cannot train is refused where it is defined."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from rfe_pyro.cli import build_parser, main
from rfe_pyro.inference.recipes import DEFAULT_RECIPE, RECIPES, Recipe

#: the study's row "the posterior recipe, the refit from both starts"
#: (benchmarks/study.py) spelled out over the paper's recipe, as docs/results.md measured it,
#: with population_fit=auto since stop 39: at paper scale (10 held-out runs) the held-out fit,
#: that row's bytes; at small scale the cross-fit (benchmarks/demo_seeds.py's section "demo
#: seeds, the population weight cross-fitted")
_STUDY_ROW = ["--recipe", "paper", "--cut", "--labelled-fraction", "1", "--label-sigma",
              "0.005,0.005", "--supervised-weight", "0", "--decoder", "hybrid:slip_noise=0.1",
              "--validate-on", "labelled", "--guide", "mixture:components=6",
              "--guide-hidden", "256", "256", "256", "--guide-fit", "simulated",
              "--prior", "state:min_scale=0.08,population_mix=true,population_fit=auto",
              "--guide-states", "envelope", "--no-warm-start", "--reverse-kl", "1",
              "--guide-start", "both"]


def test_the_default_recipe_is_the_posterior_one_and_the_paper_keeps_the_dataclasses() -> None:
    from guides import GuideSpec
    from models import ModelSpec
    from rfe_pyro.inference.train_config import TrainConfig

    assert DEFAULT_RECIPE == "posterior"
    model, guide, train = RECIPES["posterior"].specs()
    assert (model.decoder, model.prior, guide.guide) == ("hybrid", "state", "mixture")
    assert train.cut and train.guide_fit == "simulated" and train.guide_states == "envelope"
    assert train.reverse_kl == 1.0 and not train.warm_start and train.guide_start == "both"
    assert RECIPES["paper"].specs() == (ModelSpec(), GuideSpec(), TrainConfig())


def test_a_replaced_part_drops_the_recipes_arguments_for_it_and_keeps_the_rest() -> None:
    model, guide, train = RECIPES["posterior"].specs(model={"decoder": "mlp"},
                                                     train={"steps": 7})
    assert model.decoder == "mlp" and model.decoder_args == {}
    assert model.prior_args == {"min_scale": 0.08, "population_mix": True,
                                "population_fit": "auto"}
    assert guide.hidden == (256, 256, 256) and train.steps == 7 and train.cut
    model, _, _ = RECIPES["posterior"].specs(model={"decoder": "hybrid",
                                                    "decoder_args": {"slip_noise": 0.2}})
    assert model.decoder_args == {"slip_noise": 0.2}


def test_a_recipe_that_cannot_train_is_refused_where_it_is_defined() -> None:
    with pytest.raises(ValueError, match="needs cut"):
        Recipe("bad", train={"guide_fit": "simulated"})
    with pytest.raises(ValueError, match="not steps"):
        Recipe("budget", train={"steps": 10})
    Recipe("fine", train={"cut": True, "guide_fit": "exact"})


def test_flags_set_only_what_the_user_gave(tmp_path: Path) -> None:
    from rfe_pyro.cli.train import given_settings

    parse = build_parser().parse_args
    model, guide, train = given_settings(parse(["train", "d", "--out", "r"]))
    assert set(model) == {"observe"} and guide == {}
    assert not {"cut", "labelled_fraction", "guide_fit", "guide_states"} & set(train)
    _, _, train = given_settings(parse(["train", "d", "--out", "r", "--no-cut"]))
    assert train["cut"] is False and "warm_start" not in train
    _, _, train = given_settings(parse(["train", "d", "--out", "r", "--no-warm-start"]))
    assert train["warm_start"] is False
    model, guide, _ = given_settings(parse(["train", "d", "--out", "r", "--hidden", "8"]))
    assert model["hidden"] == guide["hidden"] == (8,)
    model, guide, _ = given_settings(parse(["train", "d", "--out", "r", "--hidden", "8",
                                             "--guide-hidden", "9", "9"]))
    assert model["hidden"] == (8,) and guide["hidden"] == (9, 9)


def test_a_flag_at_odds_with_the_recipe_gets_one_line_that_names_the_way_out(
        small_dataset: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "run"
    assert main(["train", str(small_dataset), "--out", str(out), "--no-cut", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "needs cut" in err[0] and "--recipe paper" in err[0]
    assert list(tmp_path.iterdir()) == []


def test_no_warm_start_under_the_papers_recipe_is_refused_in_one_line(
        small_dataset: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "run"
    assert main(["train", str(small_dataset), "--out", str(out), "--recipe", "paper",
                 "--no-warm-start", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "validate_on 'labelled'" in err[0]
    assert list(tmp_path.iterdir()) == []


def test_the_reverse_kl_without_the_simulated_refit_is_refused_in_one_line(
        small_dataset: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "run"
    assert main(["train", str(small_dataset), "--out", str(out), "--recipe", "paper",
                 "--reverse-kl", "1", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "needs guide_fit 'simulated'" in err[0]
    assert list(tmp_path.iterdir()) == []


def test_rfe_train_without_flags_is_the_study_row_byte_for_byte(
        small_dataset: Path, tmp_path: Path) -> None:
    budget = ["--steps", "30", "--batch-size", "256", "--no-baseline", "--quiet"]
    assert main(["train", str(small_dataset), "--out", str(tmp_path / "a"), *budget]) == 0
    assert main(["train", str(small_dataset), "--out", str(tmp_path / "b"), *budget,
                 *_STUDY_ROW]) == 0
    for name in ("model.pt", "guide.pt", "config.json"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    config = json.loads((tmp_path / "a" / "config.json").read_text())
    assert config["train"]["guide_states"] == "envelope" and not config["train"]["warm_start"]
    assert config["train"]["reverse_kl"] == 1.0 and config["train"]["guide_start"] == "both"
    # and the paper's recipe is another run
    assert main(["train", str(small_dataset), "--out", str(tmp_path / "c"), *budget,
                 "--recipe", "paper"]) == 0
    assert (tmp_path / "c" / "guide.pt").read_bytes() != (tmp_path / "a" / "guide.pt").read_bytes()


def test_at_paper_scale_the_default_population_fit_is_the_held_out_one() -> None:
    """The paper-scale runs on docs/results.md keep their bytes under population_fit=auto
    only while the paper's split holds out at least as many runs as a cross-fit has folds."""
    import torch

    from rfe_pyro.data.tensors import TireData
    from rfe_pyro.inference.prior_fit import FOLDS, population_fit_for
    from rfe_pyro.simulation.dataset import SPLITS

    prior = _default_prior()
    _, _, train = RECIPES["posterior"].specs()
    for scale, want in (("paper", None), ("small", "runs")):
        runs = sum(SPLITS[scale]["train"].values())
        d = TireData(torch.zeros(runs, 3), torch.zeros(runs, 2), torch.zeros(runs),
                     torch.arange(runs), ("Fx", "Fy"))
        _, val = d.split_runs(train.val_fraction, seed=0)
        assert population_fit_for(prior, val)[0] == want, (scale, len(val.run_id), FOLDS)


def _default_prior():
    from models.priors import StatePrior
    from rfe_pyro.nets import Normalizer

    model, _, _ = RECIPES["posterior"].specs()
    assert model.prior == "state"
    return StatePrior(Normalizer(2), **model.prior_args)
