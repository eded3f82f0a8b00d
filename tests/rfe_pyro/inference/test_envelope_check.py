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


def test_the_adaptive_envelope_draws_where_the_guide_is_off(model_and_rows) -> None:
    """Both ways: for a guide off at combined slip the pool's weight there is about its
    uniform share plus half (KL 2 nats there, 0 elsewhere); for the exact posterior the
    draws stay even (its KL under the floor)."""
    from rfe_pyro.inference.envelope_check import AdaptiveEnvelope

    model, rows = model_and_rows
    for guide, off in ((_OffBeyondTheRows(), True), (_ExactGuide(), False)):
        env = AdaptiveEnvelope(rows, pool=2000)
        env.refresh(model, guide, seed=7)
        w = env.weights / env.weights.sum()
        uniform = float(_combined(env.states).double().mean())  # its even share
        at_combined = float(w[_combined(env.states)].sum())
        if off:
            assert at_combined == pytest.approx(0.5 * uniform + 0.5, abs=1e-6)
        else:
            assert at_combined == pytest.approx(uniform, abs=0.01)
        drawn = env.replace(torch.zeros(4000, 3), share=0.5)
        assert torch.equal(drawn[:2000], torch.zeros(2000, 3))  # the rows' half is kept
        share = float(_combined(drawn[2000:]).double().mean())
        assert share == pytest.approx(at_combined, abs=0.04)


def test_the_adaptive_envelope_keeps_the_stream_and_refuses_to_draw_unrefreshed(
        model_and_rows) -> None:
    from rfe_pyro.inference.envelope_check import AdaptiveEnvelope

    model, rows = model_and_rows
    env = AdaptiveEnvelope(rows, pool=500)
    with pytest.raises(RuntimeError, match="before refresh"):
        env.replace(rows)
    torch.manual_seed(3)
    env.refresh(model, _OffBeyondTheRows(), seed=11)
    after = torch.rand(3)
    torch.manual_seed(3)
    assert torch.equal(after, torch.rand(3))  # the refresh did not move the global stream
    first = env.states.clone()
    env.refresh(model, _OffBeyondTheRows(), seed=11)
    assert torch.equal(first, env.states)  # the same seed, the same pool
    with pytest.raises(ValueError, match="pool >= 1"):
        AdaptiveEnvelope(rows, pool=0)
