"""The envelope check both ways, on the closed-form model of tests/guides: the exact posterior
passes; a guide that is exact at the training rows' states (pure slip, as the training
maneuvers' mostly are) and off at combined slip, which their envelope spans, fails, although it
passes at the rows' own states (what the held-out validation sees)."""

from __future__ import annotations

import pytest
import torch

from models import ModelSpec, build_model
from rfe_pyro.inference.envelope_check import check_envelope, run_envelope_check
from rfe_pyro.nets import Normalizer
from tests.guides.test_exact_posterior import _draw, _ExactGuide


def _combined(inputs: torch.Tensor) -> torch.Tensor:
    return (inputs[:, :2].abs() > 0.01).all(1)


class _OffBeyondTheRows(_ExactGuide):
    """The exact posterior at pure slip and shifted by two sd at combined slip (both slips
    over 0.01): a guide that did not learn the states the rows never reach."""

    def posterior(self, inputs, obs, *, index=None, mu_label=None):
        import pyro.distributions as dist

        q = super().posterior(inputs, obs)
        return dist.Normal(q.loc + 2.0 * _combined(inputs).float() * q.scale, q.scale)


@pytest.fixture(scope="module")
def model_and_rows():
    data = _draw(3000, seed=5)
    rows = data.inputs[~_combined(data.inputs)]  # the rows: one slip or the other
    norm = Normalizer(2).fit(data.inputs, data.obs)
    return build_model(ModelSpec(decoder="test-linear-in-mu"), norm), rows


def test_the_exact_posterior_passes_the_envelope_check(model_and_rows) -> None:
    model, rows = model_and_rows
    r = run_envelope_check(model, _ExactGuide(), rows, draws=500)
    assert r.envelope_kl_mean < 0.01 and r.rows_kl_mean < 0.01, r
    assert r.envelope_share_over_1 == 0.0
    passed, message = check_envelope(r)
    assert passed, message


def test_a_guide_off_beyond_the_rows_fails_it_where_the_rows_pass(model_and_rows) -> None:
    model, rows = model_and_rows
    r = run_envelope_check(model, _OffBeyondTheRows(), rows, draws=500)
    assert r.rows_kl_mean < 0.01, r  # what a validation on the rows' states would see
    # KL 2 nats (a two-sd shift) on the envelope's draws at combined slip, 0 elsewhere
    assert r.envelope_share_over_1 > 0.2, r
    assert r.envelope_kl_mean == pytest.approx(2.0 * r.envelope_share_over_1, rel=1e-3), r
    passed, message = check_envelope(r)
    assert not passed and "envelope" in message and "--guide-steps" in message, message


def test_the_check_keeps_the_global_random_stream_and_repeats(model_and_rows) -> None:
    model, rows = model_and_rows
    torch.manual_seed(3)
    first = run_envelope_check(model, _OffBeyondTheRows(), rows, draws=200)
    after = torch.rand(1)
    torch.manual_seed(3)
    assert run_envelope_check(model, _OffBeyondTheRows(), rows, draws=200) == first
    assert torch.equal(torch.rand(1), after)  # the stream as if the check had not run
    with pytest.raises(ValueError, match="draws must be >= 1"):
        run_envelope_check(model, _ExactGuide(), rows, draws=0)
