"""``shared_marginal``: observations whose marginal all components share (a mixture of
linear-Gaussian experts), against dense references (numpy/scipy): the tie itself, the M-step
as a weighted least-squares regression, the fitted model's marginals, eq. (10) as the
conditional likelihood p(touch | context, d)."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import scipy.special
import scipy.stats
import torch

from tacpromp_torch import TacProMPMixture
from tacpromp_torch.checkpoint import load_model, save_model
from tacpromp_torch.context import SharedMarginalEM, tie_marginal
from tacpromp_torch.em import sufficient_stats

from test_context import _context_demos, _dense, _explicit_h, _model, \
    _normalised_targets


def _spd(rng, r, scale=1.0):
    a = rng.standard_normal((r, r))
    return scale * (a @ a.T / r + 0.1 * np.eye(r))


def _conditional(m, c, lin):
    """Mean map and covariance of z given x = L z (dense): z | x ~ N(m + G (x - L m),
    C - G L C), G = C L^T (L C L^T)^-1, returned as (m - G L m, G, C - G L C)."""
    s = lin @ c @ lin.T
    gain = scipy.linalg.solve(s, lin @ c, assume_a="pos").T
    return m - gain @ lin @ m, gain, c - gain @ lin @ c


def test_tie_marginal_matches_dense_conditional_and_is_a_projection():
    rng = np.random.default_rng(0)
    r, q, d = 7, 3, 4
    means = rng.standard_normal((d, r))
    covs = np.stack([_spd(rng, r) for _ in range(d)])
    lin = rng.standard_normal((q, r))
    tm, tc = rng.standard_normal(q), _spd(rng, q, 2.0)
    t = lambda x: torch.tensor(x, dtype=torch.float64)  # noqa: E731
    new_m, new_c = tie_marginal(t(means), t(covs), t(lin), t(tm), t(tc))
    for k in range(d):
        m2, c2 = new_m[k].numpy(), new_c[k].numpy()
        np.testing.assert_allclose(lin @ m2, tm, atol=1e-12)
        np.testing.assert_allclose(lin @ c2 @ lin.T, tc, atol=1e-12)
        for a, b in zip(_conditional(means[k], covs[k], lin), _conditional(m2, c2, lin)):
            np.testing.assert_allclose(a, b, atol=1e-10)
        assert np.linalg.eigvalsh(c2).min() > 0
    again = tie_marginal(new_m, new_c, t(lin), t(tm), t(tc))
    torch.testing.assert_close(again[0], new_m, atol=1e-12, rtol=0)
    torch.testing.assert_close(again[1], new_c, atol=1e-12, rtol=0)


def test_shared_m_step_is_a_weighted_regression_on_the_shared_values():
    """cov 'full': per component, the conditional of the rest given the shared coordinates is
    the responsibility-weighted least squares of the rest on [x, 1]; x's marginal is the
    demos' (mean, population covariance + reg), the same for every component."""
    rng = np.random.default_rng(1)
    n, r, c, d, reg = 40, 5, 2, 3, 1e-9
    z = rng.standard_normal((n, r + c))
    z[:, :r] += z[:, r:] @ rng.standard_normal((c, r))
    resp = scipy.special.softmax(2 * rng.standard_normal((n, d)), -1)
    lin = np.zeros((c, r + c))
    lin[:, r:] = np.eye(c)
    x = z[:, r:]
    settings = SharedMarginalEM(d, "full", reg, 4.0, 1e-7, 10, lin=torch.tensor(lin),
                                target_mean=torch.tensor(x.mean(0)),
                                target_cov=torch.tensor(np.cov(x.T, bias=True) + reg * np.eye(c)))
    stats = sufficient_stats(torch.tensor(z)[None], torch.tensor(resp)[None])
    gmm = settings.m_step(*stats, torch.tensor([float(n)]))
    xs = np.hstack([x, np.ones((n, 1))])
    for k in range(d):
        mk, ck = gmm.means[0, k].numpy(), gmm.covs[0, k].numpy()
        np.testing.assert_allclose(mk[r:], x.mean(0), atol=1e-12)
        np.testing.assert_allclose(ck[r:, r:], np.cov(x.T, bias=True) + reg * np.eye(c),
                                   atol=1e-12)
        w = resp[:, k]
        beta = scipy.linalg.solve(xs.T @ (w[:, None] * xs), xs.T @ (w[:, None] * z[:, :r]))
        res = z[:, :r] - xs @ beta
        resid = (w[:, None] * res).T @ res / w.sum()
        slope = scipy.linalg.solve(ck[r:, r:], ck[r:, :r])          # (c, r): rest = slope^T x
        np.testing.assert_allclose(slope, beta[:c], atol=1e-8)
        np.testing.assert_allclose(mk[:r] - slope.T @ mk[r:], beta[c], atol=1e-8)
        schur = ck[:r, :r] - ck[:r, r:] @ slope
        np.testing.assert_allclose(schur, resid + reg * np.eye(r), atol=1e-8)


@pytest.fixture(scope="module")
def shared():
    demos, ctx = _context_demos()
    model = _model(shared_marginal=["object", "arm", "hand"]).fit(demos, context={"object": ctx})
    return model, demos, ctx


def _start_rows(model):
    """Dense H (12, P + c) of the arm and hand at step 0."""
    h, _ = _explicit_h(model, [("arm", [0]), ("hand", [0])], [])
    return h


def test_fitted_components_share_the_context_and_start_marginal(shared):
    model, demos, ctx = shared
    c, p = model.context_size, model.num_weights
    std = (ctx - model.ctx_offset) / model.ctx_scale
    h = np.vstack([np.hstack([np.zeros((c, p)), np.eye(c)]), _start_rows(model)])
    dense = [_dense(model, k) for k in range(model.n_components)]
    means = [h @ mu for mu, _ in dense]
    covs = [h @ cov @ h.T for _, cov in dense]
    assert model.n_components == 2
    np.testing.assert_allclose(means[0], means[1], atol=1e-9)
    np.testing.assert_allclose(covs[0], covs[1], atol=1e-9)
    np.testing.assert_allclose(means[0][:c], std.mean(0).numpy(), atol=1e-10)
    np.testing.assert_allclose(covs[0][:c, :c], np.cov(std.numpy().T, bias=True) + model.reg *
                               np.eye(c), atol=1e-9)
    # the start values' shared marginal is that of the demos' fitted weights at step 0
    w = model.extended_weights(demos, {"object": ctx}).numpy()
    x0 = w @ h[c:].T
    np.testing.assert_allclose(means[0][c:], x0.mean(0), atol=1e-9)
    np.testing.assert_allclose(covs[0][c:, c:], np.cov(x0.T, bias=True), atol=1e-6, rtol=1e-6)
    # a start or a context observed alone says nothing about the component
    raw, _ = model.preprocess(demos[:3], context={"object": ctx[:3]})
    post = model.condition({"arm": raw[:, 0, 5:], "hand": raw[:, 0, 3:5]}, at=0,
                           context={"object": ctx[:3] + 0.01})
    np.testing.assert_allclose(post.component_probs.numpy(),
                               model.log_weights.exp().expand(3, -1).numpy(), atol=1e-9)


def test_eq10_uses_the_touch_given_the_shared_values(shared):
    """log p(touch, context | d) - log p(context | d) = log N(touch | conditional on the
    context, d), computed densely with scipy; the component choice follows it."""
    model, demos, ctx = shared
    raw, _ = model.preprocess(demos[:1], context={"object": ctx[:1]})
    s = raw[0, -1, :3] + 30.0
    pose = ctx[1]
    post = model.condition({"tactile": s}, context={"object": pose})
    alone = model.condition({}, context={"object": pose})
    items = [("tactile", [model.num_steps - 1])]
    h, noise = _explicit_h(model, items, [0, 1, 2])
    y = _normalised_targets(model, items, [s[None]], [0, 1, 2], pose)
    m = 3
    cond_ll = []
    for k in range(model.n_components):
        mu, cov = _dense(model, k)
        joint = h @ cov @ h.T + np.diag(noise)
        mean = h @ mu
        gain = scipy.linalg.solve(joint[m:, m:], joint[m:, :m], assume_a="pos").T
        cm = mean[:m] + gain @ (y[m:] - mean[m:])
        cc = joint[:m, :m] - gain @ joint[m:, :m]
        cond_ll.append(scipy.stats.multivariate_normal(cm, cc).logpdf(y[:m]))
    np.testing.assert_allclose((post.log_marginal - alone.log_marginal).numpy(), cond_ll,
                               atol=1e-8)
    logits = np.array(cond_ll) + model.log_weights.numpy()
    np.testing.assert_allclose(post.component_probs.numpy(), scipy.special.softmax(logits),
                               atol=1e-10)


def test_one_component_is_unchanged_by_the_tie():
    demos, ctx = _context_demos()
    plain = _model(n_components=1).fit(demos, context={"object": ctx})
    tied = _model(n_components=1, shared_marginal=["object", "arm"]).fit(
        demos, context={"object": ctx})
    for name in ("mean", "core", "factor", "log_weights"):
        torch.testing.assert_close(getattr(tied, name), getattr(plain, name), atol=1e-9, rtol=0)


def test_shared_marginal_round_trip_and_bad_input(shared, tmp_path):
    model, demos, ctx = shared
    twin = type(model)(**model.config())
    assert twin.shared_marginal == ("object", "arm", "hand")
    path = save_model(model, tmp_path / "m.ckpt")
    back = load_model(path)
    post_a = model.condition({"tactile": demos[0, -1, :3]}, context={"object": ctx[0]})
    post_b = back.condition({"tactile": demos[0, -1, :3]}, context={"object": ctx[0]})
    torch.testing.assert_close(post_a.mean, post_b.mean)
    for bad, what in (("object", "non-empty list"), (["nope"], "neither"),
                      (["arm", "arm"], "distinct"), ([], "non-empty")):
        with pytest.raises(ValueError, match=what):
            _model(shared_marginal=bad)
    with pytest.raises(ValueError, match="both a context group and a channel group"):
        TacProMPMixture(2, {"tactile": 3, "hand": 2, "arm": 7}, context={"arm": 3},
                        shared_marginal=["arm"])
    fresh = _model(shared_marginal=["object"])
    data = fresh.prepare_fit(demos, context={"object": ctx})
    with pytest.raises(ValueError, match="no mask"):
        fresh.start_em(data, mask=torch.ones(2, len(demos), dtype=torch.bool))


def test_independent_observations_do_not_choose_but_condition():
    """``independent``: eq. (10) on the touch and the arm at a later step only (dense
    likelihoods, scipy), the posterior that of everything observed on that component (dense
    Gaussian conditioning); the start and the context alone leave the mixture weights."""
    demos, ctx = _context_demos()
    model = _model(independent=["object", "arm", "hand"]).fit(demos, context={"object": ctx})
    raw, _ = model.preprocess(demos[:2], context={"object": ctx[:2]})
    s = raw[0, -1, :3] + 40.0
    arm = raw[1, [0, 30], 5:]                       # the start (left out) and a later pose
    hand0 = raw[1, 0, 3:5]
    pose = ctx[1]
    post = model.condition({"tactile": s, "arm": arm, "hand": hand0},
                           at={"tactile": -1, "arm": [0, 30], "hand": 0},
                           context={"object": pose})
    t_last = model.num_steps - 1
    choose = [("tactile", [t_last]), ("arm", [30])]
    h_c, n_c = _explicit_h(model, choose, [])
    y_c = _normalised_targets(model, choose, [s[None], arm[1:]], [], None)
    ll = np.array([scipy.stats.multivariate_normal(h_c @ mu, h_c @ cov @ h_c.T + np.diag(n_c))
                   .logpdf(y_c) for mu, cov in (_dense(model, k)
                                                for k in range(model.n_components))])
    probs = scipy.special.softmax(ll + model.log_weights.numpy())
    np.testing.assert_allclose(post.component_probs.numpy(), probs, atol=1e-10)
    d = int(np.argmax(probs))
    assert int(post.component) == d
    every = [("tactile", [t_last]), ("arm", [0, 30]), ("hand", [0])]
    h, noise = _explicit_h(model, every, [0, 1, 2])
    y = _normalised_targets(model, every, [s[None], arm, hand0[None]], [0, 1, 2], pose)
    mu, cov = _dense(model, d)
    gain = scipy.linalg.solve(h @ cov @ h.T + np.diag(noise), h @ cov, assume_a="pos").T
    np.testing.assert_allclose(post.weights_mean.numpy(), mu + gain @ (y - h @ mu), atol=1e-8)
    alone = model.condition({"arm": raw[:, 0, 5:]}, at=0, context={"object": ctx[:2]})
    np.testing.assert_allclose(alone.component_probs.numpy(),
                               model.log_weights.exp().expand(2, -1).numpy(), atol=1e-12)
    assert type(model)(**model.config()).independent == ("object", "arm", "hand")
    with pytest.raises(ValueError, match="independent"):
        _model(independent=["nope"])


def test_select_on_a_plain_model_with_one_step_for_all_groups():
    """``select`` with an int ``at`` on a model without context: the touch alone chooses
    (the probabilities of conditioning on the touch only), the hand still conditions."""
    from small_data import SMALL, SMALL_NOISE, _small_demos
    demos = _small_demos(n=12)
    model = TacProMPMixture(2, SMALL, SMALL_NOISE, num_basis=8, num_steps=40, seed=0).fit(demos)
    both = {"tactile": demos[:3, -1, :3], "hand": demos[:3, -1, 3:5] + 0.3}
    post = model.condition(both, at=-1, select=["tactile"])
    touch = model.condition({"tactile": demos[:3, -1, :3]}, at=-1)
    torch.testing.assert_close(post.component_probs, touch.component_probs, atol=1e-12, rtol=0)
    every = model.condition(both, at=-1)
    same = post.component == every.component
    torch.testing.assert_close(post.mean[same], every.mean[same])


def test_framed_independent_choice_and_batched_start():
    """A start_object model with the placement ``independent``: the arm seen past the start is
    mapped into the frame of the observed placement to choose the component (eq. 10 on touch
    and that mapped pose only: dense likelihoods, scipy), and a batch of touch targets with one
    unbatched start state conditions each target as alone."""
    from tacpromp_torch import frames
    demos, ctx = _context_demos()
    model = _model(independent=["object", "arm", "hand"], arm_frame="start_object",
                   frame_context="object").fit(demos, context={"object": ctx})
    raw, _ = model.preprocess(demos[:2], context={"object": ctx[:2]})
    s = raw[0, -1, :3] + 40.0
    arm = raw[1, [0, 30], 5:]
    pose = ctx[1] + torch.tensor([0.01, -0.01, 0.05], dtype=torch.float64)
    post = model.condition({"tactile": s, "arm": arm}, at={"tactile": -1, "arm": [0, 30]},
                           context={"object": pose})
    alpha = model.frame_alpha[30]
    assert 0 < float(alpha)                          # past the start: the frame is needed
    rel = frames.to_frame(arm[1], torch.cat([pose, arm[0, :3]]), alpha)
    t_last = model.num_steps - 1
    choose = [("tactile", [t_last]), ("arm", [30])]
    h_c, n_c = _explicit_h(model, choose, [])
    y_c = _normalised_targets(model, choose, [s[None], rel[None]], [], None)
    ll = np.array([scipy.stats.multivariate_normal(h_c @ mu, h_c @ cov @ h_c.T + np.diag(n_c))
                   .logpdf(y_c) for mu, cov in (_dense(model, k)
                                                for k in range(model.n_components))])
    probs = scipy.special.softmax(ll + model.log_weights.numpy())
    np.testing.assert_allclose(post.component_probs.numpy(), probs, atol=1e-10)
    targets = torch.stack([raw[0, -1, :3], raw[1, -1, :3] + 40.0])
    both = model.condition({"tactile": targets, "arm": arm[0]}, at={"tactile": -1, "arm": 0},
                           context={"object": pose})
    for i in range(2):
        one = model.condition({"tactile": targets[i], "arm": arm[0]},
                              at={"tactile": -1, "arm": 0}, context={"object": pose})
        torch.testing.assert_close(both.mean[i], one.mean, rtol=0, atol=1e-10)
        torch.testing.assert_close(both.variance[i], one.variance, rtol=0, atol=1e-12)
        assert int(both.component[i]) == int(one.component)
