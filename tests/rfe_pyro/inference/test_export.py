"""Exports of a mixture guide, the default's family: its quantiles take a fixed number of
steps, so the traced graph gives the guide's own read-out on rows it was not traced on, in
TorchScript and in ONNX; a graph traced through the early-stopping icdf does not."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from guides import GuideSpec, build_guide
from models import ModelSpec, build_model
from rfe_pyro.cli.field import EXPORT_TOLERANCE
from rfe_pyro.distributions import NormalMixture1D
from rfe_pyro.inference.export import export_onnx, export_torchscript, load_exported
from rfe_pyro.inference.predict import posterior_summary
from rfe_pyro.nets import Normalizer
from tests.helpers import synthetic


class _Summary(nn.Module):
    """A mixture's summary from its raw parameters, traced like the export's module; or,
    ``by_icdf``, its quantiles by the icdf's bisection, which stops when its bracket does."""

    def __init__(self, by_icdf: bool) -> None:
        super().__init__()
        self.by_icdf = by_icdf

    def forward(self, logits, loc, scale):
        q = NormalMixture1D(logits, loc, scale, validate_args=False)  # a trace cannot branch
        if not self.by_icdf:
            return posterior_summary(q)
        return torch.stack([q.mean, q.stddev, *(q.icdf(torch.full_like(q.mean, t))
                                                for t in (0.05, 0.5, 0.95))], -1)


def _spread_rows(n: int = 400, k: int = 6):
    g = torch.Generator().manual_seed(5)
    return (torch.randn(n, k, generator=g), 0.2 + torch.rand(n, k, generator=g),
            0.01 + 0.2 * torch.rand(n, k, generator=g))


def _trace(by_icdf: bool):
    # traced on rows whose components coincide: the bracket is a point, and the
    # early-stopping icdf stops after its first step
    example = (torch.zeros(8, 6), torch.full((8, 6), 0.5), torch.full((8, 6), 0.1))
    with torch.no_grad():
        return torch.jit.trace(_Summary(by_icdf).eval(), example, check_trace=False)


# the early-stopping icdf's data-dependent stop is what a trace warns of (and freezes)
@pytest.mark.filterwarnings("ignore::torch.jit.TracerWarning")
def test_a_traced_summary_runs_every_step_on_rows_it_was_not_traced_on() -> None:
    rows = _spread_rows()
    with torch.no_grad():
        want = posterior_summary(NormalMixture1D(*rows))
        assert torch.equal(_trace(by_icdf=False)(*rows), want)
        # the failure it prevents: the early stop of the traced rows, frozen into the graph
        assert (_trace(by_icdf=True)(*rows) - want).abs().max() > 1e-3


def _mixture_guide(n: int = 2000):
    data = synthetic(n)
    norm = Normalizer(2).fit(data.inputs, data.obs)
    model = build_model(ModelSpec(), norm)
    guide = build_guide(GuideSpec(guide="mixture", guide_args={"components": 6}), norm,
                        model.prior, model.label_sigma)
    g = torch.Generator().manual_seed(6)
    with torch.no_grad():  # components apart from one another, as a trained guide's are
        for p in guide.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=g))
    return data, guide.eval()


def _want(guide, data) -> torch.Tensor:
    with torch.no_grad():
        return posterior_summary(guide.posterior(data.inputs, data.obs))


def test_torchscript_export_of_a_mixture_guide_gives_its_read_out(tmp_path) -> None:
    data, guide = _mixture_guide()
    path = tmp_path / "est.pt"
    export_torchscript(guide, path, data.inputs[:64], data.obs[:64], {"guide": "mixture"})
    module, meta = load_exported(path)
    with torch.no_grad():
        got = module(data.inputs, data.obs)
    assert meta == {"guide": "mixture"}
    assert (got - _want(guide, data)).abs().max() <= EXPORT_TOLERANCE["torchscript"]


def test_onnx_export_of_a_mixture_guide_gives_its_read_out(tmp_path) -> None:
    ort = pytest.importorskip("onnxruntime")
    data, guide = _mixture_guide()
    path = tmp_path / "est.onnx"
    export_onnx(guide, path, data.inputs[:64], data.obs[:64], {"guide": "mixture"})
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = sess.run(None, {"inputs": data.inputs.numpy(), "forces": data.obs.numpy()})[0]
    diff = (torch.as_tensor(got) - _want(guide, data)).abs()
    assert diff.max() <= EXPORT_TOLERANCE["onnx"]
    # the quantiles, by bisection on onnxruntime's erf, within the Normal guide's limit
    assert diff[:, 2:].max() <= EXPORT_TOLERANCE["torchscript"] * 10


def test_onnx_export_refuses_a_family_whose_quantiles_need_ndtri(tmp_path) -> None:
    pytest.importorskip("onnx")
    data = synthetic(200)
    norm = Normalizer(2).fit(data.inputs, data.obs)
    model = build_model(ModelSpec(), norm)
    flow = build_guide(GuideSpec(guide="flow", guide_args={"bins": 6}), norm, model.prior,
                       model.label_sigma)
    with pytest.raises(ValueError, match="Normal and Normal-mixture guides only"):
        export_onnx(flow, tmp_path / "f.onnx", data.inputs[:8], data.obs[:8], {})
    assert not (tmp_path / "f.onnx").exists()
