"""Deployment: the trained friction estimator as one self-contained TorchScript file.

The exported module maps physical inputs to the posterior summary in one forward pass,
normalizer included: ``forward(inputs (N, 3) [kappa, alpha rad, Fz N], forces (N, F) [N])
-> (N, 5) [mean, sd, q05, q50, q95] of mu``, computed by the guide's own distribution
(any family; a mixture's quantiles in a fixed number of steps, which a traced graph
needs). Given the run's training states (``states``), a sixth column, ``beyond_training``
(1.0 or 0.0), says as ``rfe estimate`` does which rows lie beyond them: a deployment
cannot ask the run where its estimates are extrapolations.
The file carries its metadata (``rfe_meta.json``: columns, guide, source run and the
SHA-256 of its weights), and loading it needs only torch::

    import json, torch
    extra = {"rfe_meta.json": ""}
    est = torch.jit.load("estimator.pt", _extra_files=extra)
    meta = json.loads(extra["rfe_meta.json"])
    summary = est(inputs, forces)
"""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import torch
from torch import Tensor, nn

from rfe_pyro.data.state_range import StateRange
from rfe_pyro.distributions import NormalMixture1D
from rfe_pyro.inference.predict import SUMMARY_COLUMNS, posterior_summary

__all__ = ["PosteriorSummary", "FlaggedSummary", "export_torchscript", "export_onnx",
           "load_exported", "OUTPUTS", "FLAGGED_OUTPUTS", "META_NAME", "summary_module"]

OUTPUTS = SUMMARY_COLUMNS
#: the outputs of an export with the training states' flag
FLAGGED_OUTPUTS = (*SUMMARY_COLUMNS, "beyond_training")
META_NAME = "rfe_meta.json"


#: the families whose summary ONNX can run: a Normal's quantiles in closed form, a Normal
#: mixture's by bisection on its cdf (erf); the others' need erfinv or ndtri
ONNX_FAMILIES = (torch.distributions.Normal, NormalMixture1D)


class PosteriorSummary(nn.Module):
    """The guide's q(mu | F, state) read out by :func:`posterior_summary` per row (a
    mixture's quantiles in a fixed number of ops, which a traced graph runs on any row)."""

    def __init__(self, guide: nn.Module) -> None:
        super().__init__()
        self.guide = guide

    def forward(self, inputs: Tensor, forces: Tensor) -> Tensor:
        return posterior_summary(self.guide.posterior(inputs, forces))


class FlaggedSummary(PosteriorSummary):
    """:class:`PosteriorSummary` and a last column, 1.0 where a row lies beyond ``states``
    (:meth:`~rfe_pyro.data.state_range.StateRange.beyond`, any way) and 0.0 where not. The
    bounds are float64 and the inputs compared in float64, so the flag is the run's on the
    float32 values a deployment passes."""

    def __init__(self, guide: nn.Module, states: StateRange) -> None:
        super().__init__(guide)
        box = [states.kappa_max, states.alpha_max, states.fz_min, states.fz_max]
        self.register_buffer("box", torch.tensor(box, dtype=torch.float64))

    def forward(self, inputs: Tensor, forces: Tensor) -> Tensor:
        summary = super().forward(inputs, forces)
        x = inputs.double()
        beyond = ((x[:, 0].abs() > self.box[0]) | (x[:, 1].abs() > self.box[1])
                  | (x[:, 2] < self.box[2]) | (x[:, 2] > self.box[3]))
        return torch.cat([summary, beyond.to(summary.dtype)[:, None]], 1)


def summary_module(guide: nn.Module, states: StateRange | None = None) -> PosteriorSummary:
    """What an export runs: the summary, with the flag of ``states`` where given."""
    module = PosteriorSummary(guide) if states is None else FlaggedSummary(guide, states)
    return module.eval()


def _ndtr_symbolic(g, x):
    """ONNX for torch.special.ndtr, which it lacks: (1 + erf(x / sqrt 2)) / 2."""
    def const(v: float):
        return g.op("Constant", value_t=torch.tensor(v, dtype=torch.float32))

    return g.op("Mul", g.op("Add", g.op("Erf", g.op("Div", x, const(math.sqrt(2.0)))),
                            const(1.0)), const(0.5))


class _NoValidation:
    """Distributions built without argument checks (a traced graph cannot branch on data)."""

    def __enter__(self) -> None:
        self.was = torch.distributions.Distribution._validate_args
        torch.distributions.Distribution.set_default_validate_args(False)

    def __exit__(self, *exc) -> None:
        torch.distributions.Distribution.set_default_validate_args(self.was)


def export_torchscript(guide: nn.Module, path: str | Path, example_inputs: Tensor,
                       example_forces: Tensor, meta: dict, states: StateRange | None = None,
                       ) -> nn.Module:
    """Trace :func:`summary_module` of ``guide`` (with ``states``' flag, where given) on
    example rows, check it on another batch size, and save it (with ``meta`` as
    rfe_meta.json) to ``path``."""
    module = summary_module(guide, states)
    with _NoValidation(), torch.no_grad(), warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        warnings.filterwarnings("ignore", category=DeprecationWarning)  # jit.trace's own
        half = max(len(example_inputs) // 2, 1)
        traced = torch.jit.trace(module, (example_inputs, example_forces),
                                 check_inputs=[(example_inputs[:half], example_forces[:half])],
                                 check_trace=True)
    with warnings.catch_warnings():
        # torch 2.13 deprecates TorchScript for torch.export; its files still load with
        # torch.jit.load, and it is what a C++ or Python deployment without Pyro can run
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        torch.jit.save(traced, str(path), _extra_files={META_NAME: json.dumps(meta)})
    return traced


def export_onnx(guide: nn.Module, path: str | Path, example_inputs: Tensor,
                example_forces: Tensor, meta: dict, states: StateRange | None = None) -> None:
    """The same summary as ONNX (run by onnxruntime), ``meta`` in the model's metadata.
    Families other than :data:`ONNX_FAMILIES` are refused (their quantiles need erfinv or
    ndtri, which ONNX lacks); export them with TorchScript."""
    import onnx

    with torch.no_grad():
        q = guide.posterior(example_inputs[:2], example_forces[:2])
    if not isinstance(q, ONNX_FAMILIES):
        raise ValueError(f"ONNX export supports the Normal and Normal-mixture guides only "
                         f"(this one is {type(q).__name__}: its quantiles need erfinv or "
                         "ndtri, which ONNX lacks); use a .pt file for TorchScript")
    # torch's ONNX exporter has no symbolic for asinh (the slip features) or ndtr (the
    # mixture's cdf); ONNX has Asinh and Erf
    torch.onnx.register_custom_op_symbolic("aten::asinh", lambda g, x: g.op("Asinh", x), 9)
    torch.onnx.register_custom_op_symbolic("aten::special_ndtr", _ndtr_symbolic, 9)
    module = summary_module(guide, states)
    with _NoValidation(), torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(module, (example_inputs, example_forces), str(path),
                          input_names=["inputs", "forces"], output_names=["summary"],
                          dynamic_axes={"inputs": {0: "rows"}, "forces": {0: "rows"},
                                        "summary": {0: "rows"}},
                          opset_version=17, dynamo=False)
    model = onnx.load(str(path))
    entry = model.metadata_props.add()
    entry.key, entry.value = META_NAME, json.dumps(meta)
    onnx.save(model, str(path))


def load_exported(path: str | Path) -> tuple[torch.jit.ScriptModule, dict]:
    """The exported estimator and its metadata (needs only torch)."""
    extra = {META_NAME: ""}
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=DeprecationWarning)  # as in the export
        module = torch.jit.load(str(path), _extra_files=extra)
    return module, json.loads(extra[META_NAME])
