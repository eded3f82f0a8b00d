"""A user-defined likelihood and decoder plug in without touching library code."""

from __future__ import annotations

import numpy as np
import pyro.distributions as dist
import pytest
import torch
from torch import nn

from guides import AmortizedNormalGuide
from models import NormalPrior, TireModel
from rfe_pyro.inference.predict import predict
from rfe_pyro.inference.svi import fit
from rfe_pyro.inference.train_config import TrainConfig
from rfe_pyro.nets import Normalizer
from tests.helpers import synthetic


class LaplaceLikelihood:
    """A user's family: Laplace errors."""

    def __call__(self, loc: torch.Tensor, scale: torch.Tensor) -> dist.Distribution:
        return dist.Laplace(loc, scale).to_event(1)


class LinearDecoder(nn.Module):
    """A user's decoder: force = mu * Fz * tanh(a * slip), constant scale."""

    def __init__(self) -> None:
        super().__init__()
        self.a = nn.Parameter(torch.tensor([10.0, -10.0]))
        self.log_s = nn.Parameter(torch.tensor([5.0, 5.0]))

    def forward(self, mu: torch.Tensor, inputs: torch.Tensor):
        slip = inputs[..., :2]
        loc = mu[..., None] * inputs[..., 2:3] * torch.tanh(self.a * slip)
        return loc, torch.exp(self.log_s).expand(loc.shape)


def test_user_likelihood_and_decoder_train_and_predict() -> None:
    data = synthetic(400)
    norm = Normalizer(2).fit(data.inputs, data.obs)
    model = TireModel(LinearDecoder(), LaplaceLikelihood(), NormalPrior(), norm)
    guide = AmortizedNormalGuide(norm)
    res = fit(model, guide, data, TrainConfig(steps=60, batch_size=128, val_every=20,
                                              progress=False))
    assert len(res.val_loss) >= 1 and all(torch.isfinite(torch.tensor(res.val_loss)))
    assert res.train_loss[-1] < res.train_loss[0]
    pred = predict(model, guide, data)
    assert pred.force_scale.shape == (400, 2) and (pred.force_scale > 0).all()


_RELOAD = r"""
import sys
import numpy as np
import torch
torch.set_num_threads(int(sys.argv[3]))
import rfe_pyro
run = rfe_pyro.load_run(sys.argv[1])  # imports the user's module from the recorded path
# the helpers only after the load: this module does not import the user's parts either
from tests.models.test_user_parts import _predictions, _weights_hash
np.save(sys.argv[4], _predictions(run, sys.argv[2]))
print(_weights_hash(run))
"""


def _weights_hash(run) -> str:
    """The hash of a loaded run's weights (model and guide)."""
    import hashlib

    h = hashlib.sha256()
    for module in (run.model, run.guide):
        for k, v in sorted(module.state_dict().items()):
            h.update(k.encode() + v.detach().cpu().numpy().tobytes())
    return h.hexdigest()


def _predictions(run, data_file) -> np.ndarray:
    from rfe_pyro.data.io import load_table
    from rfe_pyro.data.tensors import TireData

    p = predict(run.model, run.guide, TireData.from_frame(load_table(data_file, require=())))
    return np.concatenate([p.mu_loc, p.mu_scale, p.force_loc.ravel()])


def _check_fresh_process(run, run_dir, data_file, tmp) -> None:
    """A fresh process that loads the run holds the same weights, byte for byte, and
    predicts the same (to float rounding: a BLAS kernel may sum in another order with
    another memory alignment, so predictions are compared to 1e-6, not by bytes)."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    out = Path(tmp) / "fresh.npy"
    proc = subprocess.run([sys.executable, "-c", _RELOAD, str(run_dir), str(data_file),
                           str(torch.get_num_threads()), str(out)],
                          capture_output=True, text=True, cwd=root, check=False)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip().splitlines()[-1] == _weights_hash(run)
    np.testing.assert_allclose(np.load(out), _predictions(run, data_file), rtol=1e-6,
                               atol=1e-6)


def test_user_parts_save_and_reload_in_a_fresh_process(small_dataset, tmp_path) -> None:
    import json

    import rfe_pyro
    from guides import GuideSpec
    from models import ModelSpec
    from rfe_pyro.data.io import load_table
    from tests.models import user_parts  # noqa: F401 - registers the user's parts

    spec = ModelSpec(prior="user-normal", prior_args={"loc": 0.6, "scale": 0.45},
                     decoder="user-linear", decoder_args={"gain": 8.0})
    assert spec.imports == {"prior": "tests.models.user_parts:ShiftedNormalPrior",
                            "decoder": "tests.models.user_parts:LinearDecoder"}
    train = load_table(small_dataset / "train.parquet")
    run = rfe_pyro.train_run(train, tmp_path / "run", spec, GuideSpec(),
                             TrainConfig(steps=60, batch_size=256, val_every=20,
                                         progress=False))
    cfg = json.loads((tmp_path / "run" / "config.json").read_text())
    assert cfg["model"]["prior_args"] == {"loc": 0.6, "scale": 0.45}
    assert cfg["model"]["imports"]["decoder"] == "tests.models.user_parts:LinearDecoder"
    assert float(run.model.prior.scale) == 0.45 and float(run.model.decoder.a[0].detach()) != 10.0
    test_file = small_dataset / "test.parquet"
    _check_fresh_process(run, tmp_path / "run", test_file, tmp_path)


def test_cli_part_arguments_save_and_reload(small_dataset, tmp_path) -> None:
    import json

    import rfe_pyro
    from rfe_pyro.cli import main

    out = tmp_path / "run"
    assert main(["train", "--recipe", "paper",
                 str(small_dataset), "--out", str(out), "--steps", "60",
                 "--prior", "truncnormal:low=0,high=1.2", "--guide", "bounded", "--quiet",
                 "--no-baseline"]) == 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["model"]["prior"] == "truncnormal"
    assert cfg["model"]["prior_args"] == {"low": 0, "high": 1.2}
    run = rfe_pyro.load_run(out)
    assert run.model.prior.support == (0, 1.2) and run.guide.high == 1.2
    test_file = small_dataset / "test.parquet"
    _check_fresh_process(run, out, test_file, tmp_path)


def test_unknown_part_names_its_module(tmp_path) -> None:
    from models import ModelSpec

    with pytest.raises(ValueError, match="defined in nowhere_module, which cannot be imported"):
        ModelSpec.from_dict({"decoder": "gone", "imports": {"decoder": "nowhere_module:X"}})
    with pytest.raises(ValueError, match="unknown decoder 'gone'; registered: brush, hybrid"):
        ModelSpec(decoder="gone")
