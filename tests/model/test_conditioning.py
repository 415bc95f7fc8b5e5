"""Conditioning (eqs. 5-7, 10) against dense Gaussian conditioning and scipy, and its
properties (hypothesis)."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import torch
from hypothesis import given, settings, strategies as st

from tacpromp_torch import TacProMP, TacProMPMixture
from tacpromp_torch.synthetic import multimodal_demos


def test_conditioning_matches_dense_gaussian_conditioning(fitted_small, dense_prior, block_basis):
    model, demos = fitted_small
    mean_w, cov_w = dense_prior(model)
    psi = block_basis(model)                           # (T*D, P)
    t, d = model.num_steps, model.num_channels
    mu_y, cov_y = psi @ mean_w, psi @ cov_w @ psi.T
    steps = [10, 39]
    target = demos[3][steps][:, :3] + 50.0             # raw mN
    post = model.condition({"tactile": target}, at=steps)
    scale, offset = model.scale.numpy(), model.offset.numpy()
    y = ((target.numpy() - offset[:3]) / scale[:3]).reshape(-1)
    rows = np.array([s * d + c for s in steps for c in range(3)])
    s_oo = cov_y[np.ix_(rows, rows)] + np.diag(np.tile(np.full(3, 1e-2), len(steps)))
    gain = scipy.linalg.solve(s_oo, cov_y[rows], assume_a="pos").T     # (T*D, m)
    mu_post = (mu_y + gain @ (y - mu_y[rows])).reshape(t, d)
    var_post = np.diag(cov_y - gain @ cov_y[rows]).reshape(t, d)
    mean = post.mean.numpy().copy()
    mean = (mean - offset) / scale
    # the orientation is normalised in the output: compare positions, hand and tactile exactly
    np.testing.assert_allclose(mean[:, :8], mu_post[:, :8], atol=1e-8)
    q = mu_post[:, 8:]
    np.testing.assert_allclose(mean[:, 8:], q / np.linalg.norm(q, axis=1, keepdims=True),
                               atol=1e-8)
    np.testing.assert_allclose(post.variance.numpy() / scale ** 2, var_post, atol=1e-9)
    # posterior over weights, eq. (7)
    h = psi[rows]
    s = h @ cov_w @ h.T + np.diag(np.tile(np.full(3, 1e-2), len(steps)))
    l_gain = cov_w @ h.T @ np.linalg.solve(s, np.eye(len(rows)))
    np.testing.assert_allclose(post.weight_covariance().numpy(), cov_w - l_gain @ h @ cov_w,
                               atol=1e-9)


def test_marginal_likelihood_matches_scipy(fitted_small, dense_prior, block_basis):
    from scipy.stats import multivariate_normal
    model, demos = fitted_small
    mean_w, cov_w = dense_prior(model)
    psi = block_basis(model)
    rows = np.array([39 * model.num_channels + c for c in range(3)])
    h = psi[rows]
    target = demos[5][-1, :3]
    post = model.condition({"tactile": target})
    y = (target.numpy() - model.offset.numpy()[:3]) / model.scale.numpy()[:3]
    ref = multivariate_normal(h @ mean_w, h @ cov_w @ h.T + 1e-2 * np.eye(3)).logpdf(y)
    assert float(post.log_marginal[0]) == pytest.approx(ref, abs=1e-8)


def test_one_at_a_time_equals_all_at_once(fitted_small, dense_prior, block_basis):
    """The paper's online recursive form: condition, use the posterior as the next prior."""
    model, demos = fitted_small
    mean_w, cov_w = dense_prior(model)
    psi = block_basis(model)
    d = model.num_channels
    steps = [5, 20, 39]
    target = demos[2][steps][:, :3]
    y = (target.numpy() - model.offset.numpy()[:3]) / model.scale.numpy()[:3]
    mu, cov = mean_w.copy(), cov_w.copy()
    for i, s in enumerate(steps):                     # recursive, one step at a time
        h = psi[[s * d + c for c in range(3)]]
        sm = h @ cov @ h.T + 1e-2 * np.eye(3)
        gain = cov @ h.T @ np.linalg.inv(sm)
        mu = mu + gain @ (y[i] - h @ mu)
        cov = cov - gain @ h @ cov
    post = model.condition({"tactile": target}, at=steps)
    np.testing.assert_allclose(post.weights_mean.numpy(), mu, atol=1e-8)
    np.testing.assert_allclose(post.weight_covariance().numpy(), cov, atol=1e-8)


@pytest.mark.filterwarnings("ignore::tacpromp_torch.ExtrapolationWarning")  # shifts of 3 N
@settings(max_examples=25, deadline=None)
@given(step=st.integers(0, 39), shift=st.floats(-3000, 3000), group=st.sampled_from(
    ["tactile", "hand", "arm"]))
def test_conditioning_never_increases_variance(fitted_small, step, shift, group):
    model, demos = fitted_small
    prior = model.condition({})
    value = demos[0][step, model.layout.slices[group]] + shift * (group == "tactile")
    post = model.condition({group: value}, at=step)
    assert bool((post.variance <= prior.variance + 1e-12).all())
    assert bool(torch.isfinite(post.mean).all())


def test_conditioning_on_nothing_is_the_prior(fitted_small):
    model, _ = fitted_small
    mean, var = model.trajectory_distribution()
    post = model.condition({})
    assert torch.equal(post.mean, mean[0]) and torch.equal(post.variance, var[0])


@settings(max_examples=10, deadline=None)
@given(b=st.integers(1, 6), seed=st.integers(0, 1000))
def test_batched_equals_looped(b, seed):
    demos, _, _ = multimodal_demos(6, 3, seed=1)
    model = TacProMPMixture(3, num_basis=10, num_steps=50, seed=0).fit(demos)
    g = torch.Generator().manual_seed(seed)
    targets = torch.stack([demos[int(i)][-1, :15] for i in torch.randint(0, 18, (b,),
                                                                            generator=g)])
    post = model.condition({"tactile": targets})
    for i in range(b):
        single = model.condition({"tactile": targets[i]})
        assert torch.allclose(post.mean[i], single.mean, atol=1e-10)
        assert torch.allclose(post.variance[i], single.variance, atol=1e-12)
        assert int(post.component[i]) == int(single.component)


def test_autograd_reaches_the_tactile_target(fitted_small):
    model, demos = fitted_small
    s = demos[1][-1, :3].clone().requires_grad_(True)

    def f(x):
        return model.condition({"tactile": x}).mean[:, 3:8]

    assert torch.autograd.gradcheck(f, (s,), eps=1e-3, atol=1e-6)


def test_bad_observations_give_clear_errors(fitted_small):
    model, demos = fitted_small
    s = demos[0, -1, :3]
    with pytest.raises(ValueError, match="unknown channel group"):
        model.condition({"tacticle": s})
    with pytest.raises(ValueError, match="out of range"):
        model.condition({"tactile": s}, at=40)
    with pytest.raises(ValueError, match="shape"):
        model.condition({"tactile": s[:2]})
    with pytest.raises(ValueError, match="NaN"):
        model.condition({"tactile": torch.tensor([1.0, float("nan"), 0.0])})
    with pytest.raises(ValueError, match="shape"):
        model.condition({"tactile": s}, at=[1, 2])
    with pytest.raises(TypeError):
        model.fit("not demos")
    with pytest.raises(RuntimeError, match="not fitted"):
        TacProMP().condition({"tactile": torch.zeros(15)})


def test_a_batch_of_mixtures_conditions_like_each_mixture_alone():
    """LOOCV conditions a batch of fold mixtures, condition() one mixture: the same routine."""
    from tacpromp_torch.conditioning import MixtureConditioning
    demos, _, _ = multimodal_demos(6, 3, seed=1)
    model = TacProMPMixture(3, num_basis=10, num_steps=50, seed=0).fit(demos)
    targets = torch.stack([d[-1, :15] for d in demos[::4]])                 # (5, 15)
    obs, y, _ = model.observation({"tactile": targets})
    one = MixtureConditioning(model.mean, model.core, model.log_weights, model.factor,
                              model.sigma2, obs, y)
    n = y.shape[0]
    batch = MixtureConditioning(model.mean.expand(n, -1, -1), model.core.expand(n, -1, -1, -1),
                                model.log_weights.expand(n, -1), model.factor, model.sigma2,
                                obs, y)
    assert torch.equal(one.component, batch.component)
    assert torch.allclose(one.log_marginal, batch.log_marginal, atol=1e-10)
    assert torch.allclose(one.weights_mean(), batch.weights_mean(), atol=1e-10)
    post = model.condition({"tactile": targets})
    assert torch.equal(post.weights_mean, one.weights_mean())
