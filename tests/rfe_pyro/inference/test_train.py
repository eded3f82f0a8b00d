"""Training on simulated data: what the posterior learns, runs saved and reloaded exactly."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from rfe_pyro import load_run
from rfe_pyro.cli import main
from rfe_pyro.data.io import load_table
from rfe_pyro.data.tensors import TireData
from rfe_pyro.inference.predict import predict
from rfe_pyro.inference.runs import CheckpointError
from rfe_pyro.inference.train_config import TrainConfig
from tests.helpers import resign as _resign


def test_posterior_tracks_mu_where_excitation_is_high() -> None:
    # many friction values and log-uniform slips (brush tire): the learning problem, clean
    from guides import GuideSpec, build_guide
    from models import ModelSpec, build_model
    from rfe_pyro.inference.svi import fit
    from rfe_pyro.nets import Normalizer
    from tests.helpers import synthetic

    data = synthetic(20000, runs=20)
    norm = Normalizer(2).fit(data.inputs, data.obs)
    model = build_model(ModelSpec(), norm)
    guide = build_guide(GuideSpec(), norm, model.prior, model.label_sigma)
    fit(model, guide, data, TrainConfig(steps=3000, batch_size=512, lr=3e-3, progress=False))
    test = synthetic(5000, seed=9)
    pred = predict(model, guide, test)
    x = test.inputs.numpy()
    e = np.hypot(x[:, 0] / 0.02, x[:, 1] / 0.05)
    mu = test.mu.numpy()
    hi, lo = e > 2.0, e < 0.2
    assert hi.sum() > 500 and lo.sum() > 500
    err = np.abs(pred.mu_loc - mu)
    assert err[hi].mean() < 0.08 < err[lo].mean()
    assert np.corrcoef(pred.mu_loc[hi], mu[hi])[0, 1] > 0.9
    # and the uncertainty says so: wider where the data say little
    assert pred.mu_scale[lo].mean() > 4 * pred.mu_scale[hi].mean()


def test_training_history_and_files(small_run: Path) -> None:
    for name in ("config.json", "model.pt", "guide.pt", "baseline.pt", "history.json",
                 "loss.png", "manifest.json"):
        assert (small_run / name).exists()
    h = json.loads((small_run / "history.json").read_text())
    assert h["val_loss"] and min(h["val_loss"]) < h["val_loss"][0]  # the best is restored
    assert h["baseline"]["val_mse"]
    cfg = json.loads((small_run / "config.json").read_text())
    assert cfg["model"]["decoder"] == "mlp" and cfg["train"]["labelled_fraction"] == 0.5
    # the kernels' instruction set, which a byte comparison across machines must match
    import torch

    assert cfg["versions"]["cpu_capability"] == torch.backends.cpu.get_cpu_capability()


def test_reload_predicts_bit_for_bit(small_run: Path, small_dataset: Path) -> None:
    df = load_table(small_dataset / "test.parquet")
    data = TireData.from_frame(df)
    a = predict(*_mg(load_run(small_run)), data)
    b = predict(*_mg(load_run(small_run)), data)
    for field in ("mu_loc", "mu_scale", "force_loc", "force_scale"):
        assert np.array_equal(getattr(a, field), getattr(b, field))


def _mg(run):
    return run.model, run.guide


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def test_tampered_checkpoint_is_refused(small_run: Path, tmp_path: Path) -> None:
    run = _copy(small_run, tmp_path / "r")
    raw = bytearray((run / "guide.pt").read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    (run / "guide.pt").write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match="guide.pt: SHA-256 does not match"):
        load_run(run)


def test_truncated_checkpoint_is_refused(small_run: Path, tmp_path: Path) -> None:
    run = _copy(small_run, tmp_path / "r")
    (run / "model.pt").write_bytes((run / "model.pt").read_bytes()[:100])
    with pytest.raises(CheckpointError, match="model.pt: 100 bytes.*truncated"):
        load_run(run)


def test_mismatched_checkpoint_is_refused(small_run: Path, tmp_path: Path) -> None:
    run = _copy(small_run, tmp_path / "r")
    cfg = json.loads((run / "config.json").read_text())
    cfg["model"]["hidden"] = [30, 100]
    (run / "config.json").write_text(json.dumps(cfg))
    _resign(run, "config.json")  # as someone editing the config by hand might
    with pytest.raises(CheckpointError, match="model.pt: does not match the model"):
        load_run(run)


def test_missing_manifest_and_not_a_run(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="no such run directory"):
        load_run(tmp_path / "nope")
    (tmp_path / "x").mkdir()
    with pytest.raises(CheckpointError, match="manifest.json is missing"):
        load_run(tmp_path / "x")


def test_weights_are_not_unpickled_blindly(small_run: Path, tmp_path: Path) -> None:
    # a pickle with code in it, given a matching manifest, is still refused by weights_only
    run = _copy(small_run, tmp_path / "r")

    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    torch.save({"x": Evil()}, run / "model.pt")
    _resign(run, "model.pt")
    with pytest.raises(CheckpointError, match="cannot be read as weights"):
        load_run(run)


def test_train_config_validation() -> None:
    with pytest.raises(ValueError, match="elbo must be one of meanfield, trace, iwae, rws"):
        TrainConfig(elbo="wake-sleep")
    with pytest.raises(ValueError, match="rws' needs num_particles >= 2"):
        TrainConfig(elbo="rws")
    with pytest.raises(ValueError, match="lr_factor"):
        TrainConfig(lr_factor=0)
    with pytest.raises(ValueError, match="labelled_fraction"):
        TrainConfig(labelled_fraction=1.5)


def test_cli_train_errors(small_dataset: Path, tmp_path: Path, capsys) -> None:
    assert main(["train", "--recipe", "paper", str(tmp_path), "--out", str(tmp_path / "r")]) == 2
    assert "no train.parquet" in capsys.readouterr().err
    assert main(["train", "--recipe", "paper", str(small_dataset), "--out", str(tmp_path / "r"),
                 "--prior", "truncnormal", "--steps", "1"]) == 2
    assert "use guide 'bounded'" in capsys.readouterr().err


def test_validation_objective_is_deterministic_and_reports_convergence() -> None:
    from guides import GuideSpec, build_guide
    from models import ModelSpec, build_model
    from rfe_pyro.inference.losses import validation_loss
    from rfe_pyro.inference.svi import fit
    from rfe_pyro.nets import Normalizer
    from tests.helpers import synthetic

    data = synthetic(4000, runs=10)
    norm = Normalizer(2).fit(data.inputs, data.obs)
    model = build_model(ModelSpec(), norm)
    guide = build_guide(GuideSpec(), norm, model.prior, model.label_sigma)
    assert validation_loss(model, guide, data) == validation_loss(model, guide, data)
    res = fit(model, guide, data, TrainConfig(steps=300, val_every=50, batch_size=256,
                                              lr=3e-3, progress=False))
    c = res.convergence
    assert set(c) >= {"converged", "reason", "val_slope_per_1000_steps", "final_grad_norm"}
    assert c["final_grad_norm"] > 0 and len(res.lr) == len(res.val_loss)
    # 300 steps from scratch are not enough: the report says so instead of posing as done
    assert not c["converged"] and "still improving" in c["reason"]


def test_per_row_rws_weights_each_row_and_fits_the_mass_covering_kl() -> None:
    """One latent per row with an exact Gaussian posterior: the wake-phi gradient at q = p is
    zero in expectation, and q too narrow is widened (the inclusive KL punishes it)."""
    import pyro.distributions as dist

    from rfe_pyro.inference.objectives import PerRowRWS

    class _Model:  # p(mu) = N(0, 1), p(F | mu) = N(mu, 0.5^2): posterior N(0.8 F, 0.2)
        def log_joint(self, mu, inputs, obs, mu_label=None):
            return (dist.Normal(0.0, 1.0).log_prob(mu)
                    + dist.Normal(mu, 0.5).log_prob(obs[:, 0]))

    class _Guide(torch.nn.Module):
        def __init__(self, log_scale: float) -> None:
            super().__init__()
            self.log_scale = torch.nn.Parameter(torch.tensor(log_scale))

        def posterior(self, inputs, obs, *, index=None, mu_label=None):
            return dist.Normal(0.8 * obs[:, 0], self.log_scale.exp().expand(len(obs)))

    obs = torch.randn(4000, 1) * 1.2
    exact = 0.5 * torch.log(torch.tensor(0.2))
    grads = {}
    for name, ls in (("exact", float(exact)), ("narrow", float(exact) - 0.7)):
        g = _Guide(ls)
        PerRowRWS(16).differentiable_loss(_Model(), g, obs, obs).backward()
        grads[name] = float(g.log_scale.grad) / len(obs)
    assert abs(grads["exact"]) < 0.05
    assert grads["narrow"] < -0.3  # gradient descent widens the narrow guide
    with pytest.raises(ValueError, match="num_particles"):
        PerRowRWS(1)


def test_a_parameter_out_of_its_support_after_an_update_is_a_divergence() -> None:
    from rfe_pyro.inference.convergence import support_kept
    from rfe_pyro.inference.train_config import TrainingError

    def bad_scale() -> None:
        torch.distributions.Normal(torch.zeros(2), torch.zeros(2), validate_args=True)

    with pytest.raises(TrainingError, match=r"diverged: at step 5 .*try --lr 0.1"):
        with support_kept(lambda: 5, 1.0):
            bad_scale()
    # before any update it is the part's own error, and other errors are never renamed
    with pytest.raises(ValueError, match="to satisfy the constraint"):
        with support_kept(lambda: 1, 1.0):
            bad_scale()
    with pytest.raises(ValueError, match="shape"):
        with support_kept(lambda: 5, 1.0):
            raise ValueError("shape mismatch")


@pytest.mark.parametrize(("curve", "stopped", "best", "converged", "word"), [
    ([1.0, 0.9, 0.8, 0.7], False, 400, False, "still improving"),
    ([1.0, 0.9, 0.9, 0.9], False, 400, True, "step limit reached"),
    ([1.0, 0.8, 0.9, 0.95], False, 200, True, "rose after its best"),
    ([1.0, 0.8, 0.8, 0.8], True, 200, True, "early stop"),
])
def test_a_validation_curve_is_judged_both_ways(curve, stopped, best, converged,
                                                word) -> None:
    from rfe_pyro.inference.convergence import judge_curve

    j = judge_curve(curve, [100, 200, 300, 400], stopped, best, tolerance=0.002)
    assert j["converged"] is converged and word in j["reason"]


def test_the_report_warns_of_a_refit_cut_short_and_only_then() -> None:
    from rfe_pyro.evaluation.report import convergence_warnings

    done = {"converged": True, "reason": "early stop"}
    short = {"converged": False, "reason": "step limit reached, still improving"}
    (line,) = convergence_warnings({"training": done, "guide_refit": short})
    assert "the guide's refit did not converge" in line and "still improving" in line
    assert convergence_warnings({"training": done, "guide_refit": done}) == []
    assert len(convergence_warnings({"training": short})) == 1  # runs without a refit


def test_the_report_warns_of_a_guide_off_its_posterior_over_the_envelope_and_only_then(
        ) -> None:
    from rfe_pyro.evaluation.report import convergence_warnings
    from rfe_pyro.inference.envelope_check import ENVELOPE_KL_LIMIT

    done = {"converged": True, "reason": "early stop"}

    def check(kl: float) -> dict:
        return {"envelope_kl_mean": kl, "envelope_kl_median": kl / 2,
                "envelope_share_over_1": 0.34, "rows_kl_mean": 0.137}

    (line,) = convergence_warnings({"training": done, "envelope_check": check(2.276)})
    assert "2.28 nats per draw" in line and "34 % of draws" in line and "0.137" in line
    assert convergence_warnings({"training": done,
                                 "envelope_check": check(ENVELOPE_KL_LIMIT)}) == []
