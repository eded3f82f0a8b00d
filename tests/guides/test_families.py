"""Every amortized guide family is read out through the same ``posterior``: predict, the
scores at the truth, the validation objective and the label update work for each."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from guides import GuideSpec, build_guide
from models import ModelSpec, build_model
from rfe_pyro.distributions import Where1D
from rfe_pyro.inference.batches import label_rows
from rfe_pyro.inference.losses import validation_loss
from rfe_pyro.inference.predict import posterior_at_truth, predict
from rfe_pyro.nets import Normalizer
from tests.helpers import synthetic

FAMILIES = [("amortized", {}), ("mixture", {"components": 3}), ("flow", {"bins": 6})]


def _parts(guide: str, args: dict, n: int = 300):
    data = synthetic(n)
    norm = Normalizer(2).fit(data.inputs, data.obs)
    model = build_model(ModelSpec(), norm)
    g = build_guide(GuideSpec(guide=guide, guide_args=args), norm, model.prior,
                    model.label_sigma)
    return data, model, g


@pytest.mark.parametrize(("guide", "args"), FAMILIES, ids=[f[0] for f in FAMILIES])
def test_read_outs_are_the_distribution_s_own(guide: str, args: dict) -> None:
    data, model, g = _parts(guide, args)
    pred = predict(model, g, data)
    with torch.no_grad():
        q = g.posterior(data.inputs, data.obs)
    assert np.allclose(pred.mu_loc, q.mean.numpy()) and (pred.mu_scale > 0).all()
    taus = np.array([0.025, 0.5, 0.975])
    out = posterior_at_truth(g, data, taus)
    # the quantiles are q's own: its cdf at them gives the levels back
    lv = q.cdf(torch.as_tensor(out["quantiles"].T, dtype=torch.float32))
    assert np.allclose(lv.numpy(), taus[:, None], atol=1e-4)
    assert np.isfinite(out["nll"]).all() and ((out["pit"] >= 0) & (out["pit"] <= 1)).all()
    assert np.isfinite(validation_loss(model, g, data))


@pytest.mark.parametrize(("guide", "args"), FAMILIES[1:], ids=[f[0] for f in FAMILIES[1:]])
def test_labelled_rows_get_the_label_updated_normal(guide: str, args: dict) -> None:
    data, model, g = _parts(guide, args)
    labels = label_rows(data.mu, 0.5, seed=0)
    with torch.no_grad():
        q = g.posterior(data.inputs, data.obs, mu_label=labels)
        free = g.posterior(data.inputs, data.obs)
    assert isinstance(q, Where1D)
    lab = torch.isfinite(labels)
    assert 0 < int(lab.sum()) < len(lab)
    # unlabelled rows keep the family's q; labelled ones are at most as wide as sigma(state)
    assert torch.allclose(q.mean[~lab], free.mean[~lab])
    assert (q.stddev[lab] <= model.label_sigma(data.inputs[lab]) + 1e-6).all()
    assert not torch.allclose(q.mean[lab], free.mean[lab])


@pytest.mark.parametrize("guide", ["mixture", "flow"])
def test_real_line_families_refuse_a_bounded_prior(guide: str) -> None:
    data = synthetic(50)
    norm = Normalizer(2).fit(data.inputs, data.obs)
    model = build_model(ModelSpec(prior="truncnormal"), norm)
    with pytest.raises(ValueError, match="bounded"):
        build_guide(GuideSpec(guide=guide), norm, model.prior, model.label_sigma)


def test_family_arguments_are_validated() -> None:
    with pytest.raises(ValueError, match="components"):
        _parts("mixture", {"components": 0})
    with pytest.raises(ValueError, match="bins"):
        _parts("flow", {"bins": 1})


@pytest.mark.parametrize(("guide", "args"), FAMILIES, ids=[f[0] for f in FAMILIES])
@pytest.mark.parametrize("elbo", ["iwae", "rws"])
def test_multi_particle_objectives_train_every_family(guide: str, args: dict, elbo: str) -> None:
    from rfe_pyro.inference.batches import joint_parameters
    from rfe_pyro.inference.losses import make_elbo

    data, model, g = _parts(guide, args, n=128)
    labels = label_rows(data.mu, 0.5, seed=0)
    loss = make_elbo(elbo, 4).differentiable_loss(model, g, data.inputs, data.obs,
                                                  mu_label=labels, index=torch.arange(128),
                                                  num_data=128)
    loss.backward()
    grads = [p.grad for p in joint_parameters(model, g) if p.grad is not None]
    assert torch.isfinite(loss) and grads and all(torch.isfinite(x).all() for x in grads)
    assert any(float(x.abs().max()) > 0 for x in grads)


@pytest.mark.parametrize(("guide", "args"), FAMILIES, ids=[f[0] for f in FAMILIES])
def test_read_outs_in_chunks_equal_one_pass(guide: str, args: dict) -> None:
    # chunks that fit the cache (the default) against all rows at once: the same values to
    # the last bit (vectorized and scalar float kernels may differ there)
    data, model, g = _parts(guide, args, n=700)
    taus = (np.arange(99) + 0.5) / 99
    a, b = posterior_at_truth(g, data, taus), posterior_at_truth(g, data, taus, chunk=700)
    for k in a:
        np.testing.assert_allclose(a[k], b[k], rtol=1e-5, atol=1e-6, err_msg=k)
    pa, pb = predict(model, g, data), predict(model, g, data, chunk=700)
    np.testing.assert_allclose(pa.force_loc, pb.force_loc, rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(pa.force_scale, pb.force_scale, rtol=1e-5, atol=1e-3)
