"""`rfe train`'s summary line gives each phase its own seconds: history.json's count the
whole fit, the guide's refit included."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace


def _run(refit: dict | None) -> SimpleNamespace:
    history = {"val_loss": [12.3, 12.2], "seconds": 150.0, "steps_run": 1000,
               "best_step": 750, "stopped_early": False}
    if refit is not None:
        history["guide_fit"] = refit
    return SimpleNamespace(history=history, config={
        "model": {"decoder": "hybrid", "prior": "state", "likelihood": "gaussian"},
        "guide": {"guide": "mixture"}, "data": {"rows": 46260},
        "train": {"guide_fit": "simulated", "reverse_kl": 1.0}})


def test_the_first_phase_is_not_charged_the_refit(capsys) -> None:
    from rfe_pyro.cli.train import print_trained

    print_trained(_run({"val_loss": [12.19], "seconds": 110.0, "steps_run": 3000,
                         "best_step": 2000}), Path("run"))
    first, refit = capsys.readouterr().out.splitlines()[:2]
    assert "1000 steps in 40 s" in first
    assert "3000 steps in 110 s" in refit


def test_without_a_refit_the_fit_has_all_the_seconds(capsys) -> None:
    from rfe_pyro.cli.train import print_trained

    print_trained(_run(None), Path("run"))
    assert "1000 steps in 150 s" in capsys.readouterr().out


def test_the_baseline_says_where_it_trained(capsys) -> None:
    from rfe_pyro.cli.train import print_trained

    run = _run(None)
    base = {"val_steps": [250, 500], "val_mse": [0.02, 0.01], "steps_run": 600,
            "best_step": 500, "seconds": 44.6}
    run.history["baseline"] = {**base, "beside": True, "waited": 0.2}
    print_trained(run, Path("run"))
    assert ("and the L2 baseline: 600 steps in 45 s, validation MSE 0.01000 at step 500 "
            "beside the fit, in its own process (the fit waited 0 s for it)"
            in capsys.readouterr().out)
    run.history["baseline"] = {**base, "beside": False}
    print_trained(run, Path("run"))
    said = capsys.readouterr().out
    assert "and the L2 baseline: 600 steps in 45 s, validation MSE 0.01000 at step 500\n" in said
    run.history["baseline"] = {"val_steps": [250], "val_mse": [0.02]}  # an older history
    print_trained(run, Path("run"))
    assert "L2 baseline" not in capsys.readouterr().out
