"""The per-step prior variance is formed on first use, once per fitted state: it equals the dense
diag(Psi Sigma Psi^T) of eq. (3), never goes stale (refit, load, dtype change), and checkpoints
written with it as a buffer (earlier versions) still load."""
from __future__ import annotations

import numpy as np
import torch

from tacpromp_torch import TacProMPMixture
from tacpromp_torch.checkpoint import load_model, save_model
from tacpromp_torch.synthetic import multimodal_demos

SMALL = dict(num_basis=8, num_steps=30, seed=0)


def _dense_variance(model, dense_prior, block_basis):
    """diag(Psi Sigma_d Psi^T) of every component from the dense prior, (C, T, D)."""
    psi = block_basis(model)
    t, d = model.num_steps, model.num_channels
    return np.stack([np.diag(psi @ dense_prior(model, c)[1] @ psi.T).reshape(t, d)
                     for c in range(model.n_components)])


def test_prior_variance_equals_the_dense_one_and_follows_every_new_state(tmp_path, dense_prior,
                                                                         block_basis):
    demos_a = multimodal_demos(4, 3, seed=1, length_range=(40, 60))[0]
    demos_b = multimodal_demos(5, 3, seed=2, length_range=(40, 60))[0]
    model = TacProMPMixture(2, **SMALL).fit(demos_a)
    np.testing.assert_allclose(model.prior_var.numpy(), _dense_variance(model, dense_prior, block_basis), rtol=1e-9,
                               atol=1e-12)
    first = model.prior_var
    model.fit(demos_b)                                   # a refit: a new state, a new variance
    fresh = TacProMPMixture(2, **SMALL).fit(demos_b)
    assert not torch.equal(model.prior_var, first)
    assert torch.equal(model.prior_var, fresh.prior_var)
    np.testing.assert_allclose(model.prior_var.numpy(), _dense_variance(model, dense_prior, block_basis), rtol=1e-9,
                               atol=1e-12)
    as32 = TacProMPMixture(2, **SMALL).fit(demos_b).float()   # a dtype change: recomputed
    assert as32.prior_var.dtype == torch.float32
    torch.testing.assert_close(as32.prior_var.double(), fresh.prior_var, rtol=1e-4, atol=1e-7)
    loaded = load_model(save_model(model, tmp_path / "m.pt"))
    assert "prior_var" not in loaded.state_dict()        # derived, not stored
    assert torch.equal(loaded.prior_var, fresh.prior_var)


def test_a_checkpoint_holding_the_prior_variance_still_loads(tmp_path):
    demos = multimodal_demos(4, 3, seed=1, length_range=(40, 60))[0]
    model = TacProMPMixture(2, **SMALL).fit(demos)
    path = save_model(model, tmp_path / "old.pt")
    payload = torch.load(path, weights_only=False)
    payload["state_dict"]["prior_var"] = model.prior_var.clone()   # as earlier versions wrote
    torch.save(payload, path)
    back = load_model(path)
    s = demos[0][-1, :15]
    post, ref = back.condition({"tactile": s}), model.condition({"tactile": s})
    assert torch.equal(post.mean, ref.mean) and torch.equal(post.variance, ref.variance)
