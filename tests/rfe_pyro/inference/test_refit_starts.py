"""Where the guide's refit starts: the guide as built or as trained, and the best of K starts."""

from __future__ import annotations

import copy
import time

import pytest
import torch

from guides import GuideSpec, build_guide
from models import ModelSpec, build_model
from rfe_pyro.inference import refit
from rfe_pyro.inference.convergence import kept_val
from rfe_pyro.inference.refit import fit_guide
from rfe_pyro.inference.svi import fit, split_and_label
from rfe_pyro.inference.train_config import RESTART_SEED, TrainConfig, TrainingError
from rfe_pyro.nets import Normalizer, reinitialized
from tests.helpers import synthetic

#: a cut fit without the warm start whose refit runs on draws from its model
_COLD = {"steps": 150, "batch_size": 256, "lr": 3e-3, "val_every": 50, "progress": False,
         "cut": True, "guide_fit": "simulated", "validate_on": "labelled",
         "val_fraction": 0.25, "warm_start": False, "guide_steps": 50}


def _parts(data):
    norm = Normalizer(2).fit(data.inputs, data.obs)
    model = build_model(ModelSpec(), norm)
    guide = build_guide(GuideSpec(guide="mixture", guide_args={"components": 2}), norm,
                        model.prior, model.label_sigma)
    return model, guide


def _first_weight(module: torch.nn.Module) -> torch.Tensor:
    return next(m for m in module.modules() if isinstance(m, torch.nn.Linear)).weight


@pytest.mark.parametrize("start", ["trained", "built"])
def test_the_refit_starts_from_the_guide_its_config_names(start: str) -> None:
    data = synthetic(1600, runs=6)
    model, guide = _parts(data)
    as_built = copy.deepcopy(guide)
    config = TrainConfig(**_COLD, guide_start=start)
    res = fit(model, guide, data, config)
    train, val, _ = split_and_label(data, None, config)
    # the refit's objective at its start, for the guide as built, against the frozen model
    again = fit_guide(model, as_built, train, val, TrainConfig(**{**_COLD, "guide_steps": 1}))
    if start == "built":
        assert res.guide_fit["val_loss0"] == pytest.approx(again["val_loss0"], rel=1e-6)
    else:  # the first phase moved the guide (the labelled rows' objective trains it)
        assert res.guide_fit["val_loss0"] != pytest.approx(again["val_loss0"], rel=1e-3)


def test_a_start_from_the_guide_as_built_needs_no_warm_start_and_a_known_name() -> None:
    with pytest.raises(ValueError, match="guide_start 'built' .* warm_start False"):
        TrainConfig(cut=True, guide_fit="simulated", validate_on="labelled", guide_start="built")
    with pytest.raises(ValueError, match="guide_start must be one of trained, built"):
        TrainConfig(guide_start="fresh")


def test_refits_from_both_starts_keep_the_better_byte_for_byte() -> None:
    data = synthetic(1600, runs=6)
    guides, fits = {}, {}
    for start in ("trained", "built", "both"):
        torch.manual_seed(0)  # the same parts each time
        model, guide = _parts(data)
        fits[start] = fit(model, guide, data, TrainConfig(**_COLD, guide_start=start))
        guides[start] = guide.state_dict()
    both = fits["both"].guide_fit
    assert [st["start"] for st in both["starts"]] == ["trained", "built"]
    best = {k: min(fits[k].guide_fit["val_loss"]) for k in ("trained", "built")}
    assert best["trained"] != best["built"]  # else this test could not tell them apart
    assert [st["best_val"] for st in both["starts"]] == [best["trained"], best["built"]]
    kept = min(best, key=best.get)
    assert both["starts"][both["chosen"]]["start"] == kept
    for name, value in guides[kept].items():  # each start alone, byte for byte
        assert torch.equal(guides["both"][name], value), name
    assert both["val_loss"] == fits[kept].guide_fit["val_loss"]


def test_both_starts_need_a_refit_and_held_out_runs() -> None:
    with pytest.raises(ValueError, match="guide_start 'both' .* guide_fit 'exact' or"):
        TrainConfig(guide_start="both")
    with pytest.raises(ValueError, match="guide_start 'both' .* val_fraction > 0"):
        TrainConfig(cut=True, guide_fit="exact", val_fraction=0.0, guide_start="both")
    # the warm start is kept for the trained start: comparing it with a fresh one is allowed
    assert TrainConfig(cut=True, guide_fit="exact", guide_start="both").warm_start


def test_restarts_need_a_refit_and_held_out_runs() -> None:
    with pytest.raises(ValueError, match="guide_restarts must be >= 1"):
        TrainConfig(guide_restarts=0)
    with pytest.raises(ValueError, match="guide_restarts > 1 .* guide_fit 'exact' or"):
        TrainConfig(guide_restarts=2)
    with pytest.raises(ValueError, match="val_fraction > 0"):
        TrainConfig(cut=True, guide_fit="exact", val_fraction=0.0, guide_restarts=2)
    assert TrainConfig(cut=True, guide_fit="exact", guide_restarts=3).guide_restarts == 3


def test_reinitialized_draws_new_linear_weights_under_its_seed_and_keeps_the_stream() -> None:
    data = synthetic(200)
    _, guide = _parts(data)
    before = copy.deepcopy(guide.state_dict())
    torch.manual_seed(5)
    expected = torch.rand(3)
    torch.manual_seed(5)
    a = reinitialized(copy.deepcopy(guide), 7)
    assert torch.equal(torch.rand(3), expected)  # the global stream is where it was
    b = reinitialized(copy.deepcopy(guide), 7)
    c = reinitialized(copy.deepcopy(guide), 8)
    assert torch.equal(_first_weight(a), _first_weight(b))
    assert not torch.equal(_first_weight(a), _first_weight(c))
    assert not torch.equal(_first_weight(a), before[next(k for k in before
                                                         if k.endswith("weight"))])
    # what is not a linear layer (the mixture's component offsets, the normalizer) is kept
    for name, value in before.items():
        if "offsets" in name or "normalizer" in name:
            assert torch.equal(a.state_dict()[name], value)


def test_restarts_keep_the_start_with_the_lowest_held_out_objective(monkeypatch) -> None:
    data = synthetic(400, runs=4)
    model, guide = _parts(data)
    train, val = data.split_runs(0.25, seed=0)
    initial = copy.deepcopy(guide.state_dict())
    bests = [3.0, 1.0, 2.0]  # start 1 is the best: neither the first nor the last
    entry: list[torch.Tensor] = []

    draws: list[torch.Tensor] = []

    def fake_refit(model, guide, data, val, config, position=None) -> dict:
        k = len(entry)
        entry.append(_first_weight(guide).detach().clone())
        draws.append(torch.rand(2))  # what this start's refit would draw
        with torch.no_grad():
            _first_weight(guide).fill_(float(k))  # marks the guide this start leaves
        return {"val_loss": [bests[k] + 1.0, bests[k]], "best_val": bests[k],
                "steps_run": 10 * (k + 1), "best_step": 5, "seconds": 1.5, "val_loss0": 9.0,
                "envelope_check": {"envelope_kl_mean": 0.1 * k}}

    monkeypatch.setattr(refit, "_refit", fake_refit)
    config = TrainConfig(cut=True, guide_fit="simulated", guide_restarts=3, seed=4)
    stream = torch.get_rng_state()
    t0 = time.perf_counter()
    out = fit_guide(model, guide, train, val, config)
    wall = time.perf_counter() - t0
    assert out["chosen"] == 1 and out["steps_run"] == 20
    assert [st["best_val"] for st in out["starts"]] == bests
    assert [st["envelope_kl"] for st in out["starts"]] == [0.0, 0.1, 0.2]  # each start's
    assert out["envelope_check"] == {"envelope_kl_mean": 0.1}  # the kept start's
    assert [st["seconds"] for st in out["starts"]] == [1.5] * 3  # each start's own time
    assert 0 < out["seconds"] <= wall and out["workers"] == 1  # the wall time, one process
    assert bool((_first_weight(guide) == 1.0).all())  # the kept start's guide
    # start 0 from the guide as given; start k from it re-initialized under seed + 1000 k
    assert torch.equal(entry[0], initial[next(k for k in initial if k.endswith("weight"))])
    for k in (1, 2):
        ref = copy.deepcopy(guide)
        ref.load_state_dict(initial)
        assert torch.equal(entry[k], _first_weight(reinitialized(ref, 4 + RESTART_SEED * k)))
    assert not torch.equal(entry[1], entry[2])
    # every start draws the same stream, and the kept start's stream goes on
    assert torch.equal(draws[0], draws[1]) and torch.equal(draws[0], draws[2])
    after = torch.rand(1)
    torch.set_rng_state(stream)
    torch.rand(2)
    assert torch.equal(torch.rand(1), after)
    assert [st["start"] for st in out["starts"]] == ["given", "re-initialized 1",
                                                     "re-initialized 2"]


def test_one_start_is_the_refit_itself(monkeypatch) -> None:
    calls = []
    monkeypatch.setattr(refit, "_refit", lambda *a: calls.append(a) or {"val_loss": [1.0]})
    data = synthetic(200, runs=4)
    model, guide = _parts(data)
    out = fit_guide(model, guide, data, data, TrainConfig(cut=True, guide_fit="exact"))
    assert out == {"val_loss": [1.0]} and len(calls) == 1  # no starts recorded, no copies


def test_rfe_train_with_two_refit_starts_says_which_it_kept(small_dataset, tmp_path,
                                                            capsys) -> None:
    import json

    from rfe_pyro.cli import main

    out = tmp_path / "run"
    assert main(["train", "--recipe", "paper", str(small_dataset), "--out", str(out),
                 "--steps", "100", "--cut", "--guide-fit", "simulated", "--guide-hidden",
                 "16", "16", "--label-sigma", "0.005,0.005", "--supervised-weight", "0",
                 "--validate-on", "labelled", "--no-warm-start", "--guide-start", "built",
                 "--guide-restarts", "2", "--guide-steps", "60", "--no-baseline",
                 "--workers", "2", "--quiet"]) == 0
    h = json.loads((out / "history.json").read_text())
    starts = h["guide_fit"]["starts"]
    assert len(starts) == 2 and h["guide_fit"]["chosen"] in (0, 1)
    kept = starts[h["guide_fit"]["chosen"]]["start"]
    assert kept in ("built", "re-initialized 1")
    said = capsys.readouterr()
    assert f"of 2 starts, kept start {h['guide_fit']['chosen'] + 1} ({kept})" in said.out
    assert h["guide_fit"]["workers"] == 2 and "(2 processes side by side)" in said.out
    env = h["guide_fit"]["envelope_check"]  # the kept guide over the rows' envelope
    assert env["draws"] == 4000 and env["envelope_kl_mean"] == pytest.approx(
        starts[h["guide_fit"]["chosen"]]["envelope_kl"])
    # said either way: passed on stdout, a warning on stderr
    assert "envelope of the training and held-out rows' states" in said.out + said.err
    assert min(h["guide_fit"]["val_loss"]) == min(st["best_val"] for st in starts)


def test_restarts_without_held_out_rows_are_refused_before_any_refit(monkeypatch) -> None:
    calls = []
    monkeypatch.setattr(refit, "_refit", lambda *a: calls.append(a) or {"val_loss": [1.0]})
    data = synthetic(200, runs=4)
    model, guide = _parts(data)
    with pytest.raises(ValueError, match="needs held-out rows"):
        fit_guide(model, guide, data, None,
                  TrainConfig(cut=True, guide_fit="exact", guide_restarts=2))
    assert calls == []


def test_the_history_gives_the_kept_guides_validation_value(monkeypatch) -> None:
    # the early stopping keeps a state only for a gain of min_delta, so a later, smaller gain
    # leaves the curve's minimum below the kept guide's value; the history must give the
    # kept guide's (what the refit's starts are compared by). A coarse min_delta makes such
    # gains common on a small fit.
    from dataclasses import dataclass

    @dataclass
    class Coarse(refit.EarlyStopping):
        min_delta: float = 0.02

    monkeypatch.setattr(refit, "EarlyStopping", Coarse)
    data = synthetic(1600, runs=6)
    model, guide = _parts(data)
    config = TrainConfig(**{**_COLD, "guide_steps": 600, "val_every": 25, "patience": 30})
    res = fit(model, guide, data, config)
    h = res.guide_fit
    assert min(h["val_loss"]) < h["best_val"]  # the case the curve's minimum misreports
    assert h["best_val"] == h["val_loss"][h["val_steps"].index(h["best_step"])]
    _, val, _ = split_and_label(data, None, config)
    assert refit.refit_objective(model, guide, val, config) == pytest.approx(h["best_val"],
                                                                           rel=1e-9)
    assert res.best_val == res.val_loss[res.val_steps.index(res.best_step)]
    assert kept_val(h) == h["best_val"]
    assert kept_val({"val_loss": [3.0, 2.0]}) == 2.0  # a history from before best_val


def test_starts_side_by_side_in_processes_give_the_same_bytes() -> None:
    # the starts are independent given the stream, so spreading them over spawned
    # processes must change nothing: the kept guide, every start's history and the stream
    data = synthetic(1600, runs=6)
    config = TrainConfig(**_COLD, guide_start="both")
    guides, fits, after = {}, {}, {}
    for workers in (1, 2):
        torch.manual_seed(0)  # the same parts each time
        model, guide = _parts(data)
        fits[workers] = fit(model, guide, data, config, workers=workers)
        guides[workers] = guide.state_dict()
        after[workers] = torch.rand(3)  # where the kept start left the stream
    one, two = fits[1].guide_fit, fits[2].guide_fit
    assert [st["best_val"] for st in one["starts"]] == [st["best_val"] for st in two["starts"]]
    assert one["starts"][0]["best_val"] != one["starts"][1]["best_val"]  # two real starts
    assert one["chosen"] == two["chosen"] and one["val_loss"] == two["val_loss"]
    for name, value in guides[1].items():
        assert torch.equal(guides[2][name], value), name
    assert torch.equal(after[1], after[2])


def test_starts_in_processes_leave_the_callers_rows_where_they_are() -> None:
    # sent as the pool pickles tensors, the rows would move into shared memory in place
    data = synthetic(800, runs=6)
    model, guide = _parts(data)
    train, val = data.split_runs(0.25, seed=0)
    out = fit_guide(model, guide, train, val, TrainConfig(**_COLD, guide_restarts=2),
                    workers=2)
    assert out["workers"] == 2
    assert not any(t.is_shared() for d in (train, val) for t in (d.inputs, d.obs, d.mu))


def test_a_guide_from_main_runs_its_starts_here(monkeypatch) -> None:
    # a spawned worker cannot import a class defined in a notebook's __main__: such a
    # model or guide must run its starts in this process, not fail in a worker
    monkeypatch.setattr(refit, "spawn_pool", lambda n: pytest.fail("no pool for __main__ parts"))
    data = synthetic(800, runs=6)
    model, guide = _parts(data)
    monkeypatch.setattr(type(guide), "__module__", "__main__")
    train, val = data.split_runs(0.25, seed=0)
    out = fit_guide(model, guide, train, val, TrainConfig(**_COLD, guide_restarts=2),
                    workers=2)
    assert len(out["starts"]) == 2


def test_workers_must_be_positive() -> None:
    data = synthetic(200, runs=4)
    model, guide = _parts(data)
    with pytest.raises(ValueError, match="workers must be >= 1, got 0"):
        fit_guide(model, guide, data, data, TrainConfig(cut=True, guide_fit="exact"),
                  workers=0)


def test_rfe_train_refuses_no_workers_in_one_line(small_dataset, tmp_path, capsys) -> None:
    from rfe_pyro.cli import main

    out = tmp_path / "run"
    assert main(["train", str(small_dataset), "--out", str(out), "--workers", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: rfe train: --workers must be >= 1, got 0"] and not out.exists()


def _diverge_in_a_worker(message: str) -> None:
    raise TrainingError(message)


def test_a_start_that_diverges_in_a_worker_is_a_training_error_here() -> None:
    # the caller (train_run) writes nothing on a TrainingError: a start side by side must
    # surface as one, not as a broken pool or another exception type
    from rfe_pyro.processes import spawn_pool

    with spawn_pool(1) as pool, pytest.raises(TrainingError, match="diverged at step 7"):
        pool.submit(_diverge_in_a_worker, "diverged at step 7").result()
