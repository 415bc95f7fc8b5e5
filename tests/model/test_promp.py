"""The single primitive (section II-C): its fit against a dense reference, preprocessing
(quaternion signs, constant channels, joint angles) and the state_dict round trip."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from tacpromp_torch import TacProMP
from tacpromp_torch.synthetic import multimodal_demos


def test_weight_covariance_is_sample_covariance_plus_loading(fitted_small, dense_prior):
    model, demos = fitted_small
    raw, normalised = model.preprocess(demos)
    phi = model.basis.numpy()
    w = np.stack([[np.linalg.solve(phi.T @ phi + model.ridge * np.eye(8),
                                   phi.T @ normalised[n, :, d].numpy())
                   for d in range(12)] for n in range(len(demos))]).reshape(len(demos), -1)
    mean, cov = dense_prior(model)
    np.testing.assert_allclose(mean, w.mean(0), atol=1e-9)
    ref = np.cov(w.T, bias=True) + model.reg * np.eye(w.shape[1])
    np.testing.assert_allclose(cov, ref, atol=1e-9)


def test_rank_limit_is_probabilistic_pca_of_the_weights(dense_prior):
    demos, _, _ = multimodal_demos(10, 3, seed=4)
    model = TacProMP(num_basis=6, num_steps=40, max_rank=5).fit(demos)
    raw, normalised = model.preprocess(demos)
    w = model.weights(normalised).numpy()
    lam = np.linalg.eigvalsh(np.cov(w.T, bias=True))[::-1]
    p, q = w.shape[1], 5
    extra = lam[q:].sum() / (p - q)
    _, cov = dense_prior(model)
    got = np.linalg.eigvalsh(cov)[::-1]
    np.testing.assert_allclose(got[:q], lam[:q] + model.reg, rtol=1e-8)
    np.testing.assert_allclose(got[q:], model.reg + extra, rtol=1e-6)


def test_state_dict_round_trip_gives_the_same_posterior(fitted_small):
    model, demos = fitted_small
    twin = TacProMP(**{k: v for k, v in model.config().items()})
    twin.load_state_dict(model.state_dict())
    s = demos[0][-1, :3]
    a, b = model.condition({"tactile": s}), twin.condition({"tactile": s})
    assert torch.equal(a.mean, b.mean) and torch.equal(a.variance, b.variance)


def test_constant_tactile_channel_does_not_divide_by_zero(small_demos, small_promp):
    demos = small_demos()
    demos[..., 1] = 0.0                               # a finger that never touches
    model = small_promp().fit(demos)
    post = model.condition({"tactile": demos[0, -1, :3]})
    assert bool(torch.isfinite(post.mean).all()) and bool(torch.isfinite(post.variance).all())


def test_quaternion_sign_flips_do_not_change_the_fit(small_demos, small_promp):
    demos = small_demos()
    flipped = demos.clone()
    flipped[::2, :, 8:] *= -1                        # q and -q: the same rotations
    flipped[1, 20:, 8:] *= -1                        # a sign jump inside one demo
    a = small_promp().fit(demos)
    b = small_promp().fit(flipped)
    s = demos[0, -1, :3]
    pa, pb = a.condition({"tactile": s}), b.condition({"tactile": s})
    assert torch.allclose(pa.mean, pb.mean, atol=1e-9)
    assert torch.allclose(pa.mean[:, 8:].norm(dim=-1), torch.ones(40, dtype=torch.float64))


def test_joint_angles_in_a_quaternion_group_are_refused(small_demos, small_promp):
    demos = small_demos()
    demos[..., 8:] = 2.0                              # joints, not a quaternion
    with pytest.raises(ValueError, match="orientation=None"):
        small_promp().fit(demos)
    small_promp(orientation=None).fit(demos)
