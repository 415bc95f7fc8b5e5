"""The structured, lazy posterior against dense Gaussian conditioning (numpy/scipy, built from
the model's buffers): many observed channels, channels observed at several steps, a context,
a batch of targets; the variance is computed only when read, once per layout and component."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

from tacpromp_torch import TacProMPMixture
from tacpromp_torch import conditioning as cond

LAYOUT = {"tactile": 30, "hand": 5, "arm": 7}
NOISE = {"tactile": 1e-2, "hand": 1e-3, "arm": 1e-4}
K, T = 8, 30


def _demos(n=25, seed=0, channels=42):
    g = torch.Generator().manual_seed(seed)
    s = torch.linspace(0, 1, T, dtype=torch.float64)
    amp = torch.randn(n, 1, channels, generator=g, dtype=torch.float64)
    freq = 1 + 2 * torch.rand(n, 1, channels, generator=g, dtype=torch.float64)
    mode = (torch.arange(n) % 2).to(torch.float64)[:, None, None]
    return amp * torch.sin(freq * 3 * s[:, None]) + 2 * mode * s[:, None]


def _model(**kw):
    return TacProMPMixture(2, LAYOUT, NOISE, num_basis=K, num_steps=T, orientation=None,
                           seed=0, n_init=2, **kw)


@pytest.fixture(scope="module")
def fitted():
    demos = _demos()
    return _model().fit(demos), demos


def _dense_reference(model, rows, y, noise, ctx_rows=(), ctx_noise=()):
    """Dense eq. (10) and eq. (7) through eq. (3): the most probable component's posterior
    trajectory mean and per-step variance (T, D), normalised units. ``rows``: [(channel,
    step)] of the observed trajectory values, ``ctx_rows``: observed context entries."""
    d = model.num_channels
    p = d * K
    basis = model.basis.numpy()
    u = model.factor.numpy()
    size = u.shape[0]
    h = np.zeros((len(rows) + len(ctx_rows), size))
    for j, (c, t) in enumerate(rows):
        h[j, c * K:(c + 1) * K] = basis[t]
    for j, i in enumerate(ctx_rows):
        h[len(rows) + j, p + i] = 1.0
    s_y = np.diag(np.concatenate([noise, ctx_noise]))
    logp = []
    for comp in range(model.n_components):
        mu = model.mean[comp].numpy()
        cov = u @ model.core[comp].numpy() @ u.T + float(model.sigma2) * (np.eye(size) - u @ u.T)
        logp.append(multivariate_normal(h @ mu, h @ cov @ h.T + s_y).logpdf(y))
    comp = int(np.argmax(np.array(logp) + model.log_weights.numpy()))
    mu = model.mean[comp].numpy()
    cov = u @ model.core[comp].numpy() @ u.T + float(model.sigma2) * (np.eye(size) - u @ u.T)
    s = h @ cov @ h.T + s_y
    gain = np.linalg.solve(s, h @ cov).T                      # Sigma H^T S^-1 (size, m)
    w = mu + gain @ (y - h @ mu)
    cov_post = cov - gain @ h @ cov
    psi = np.kron(np.eye(d), basis)                           # (D T, D K), channel-major
    mean = (psi @ w[:p]).reshape(d, T).T
    var = np.einsum("ij,jk,ik->i", psi, cov_post[:p, :p], psi).reshape(d, T).T
    return comp, mean, var


def _normalised(model, post):
    scale, offset = model.scale.numpy(), model.offset.numpy()
    return (post.mean.numpy() - offset) / scale, post.variance.numpy() / scale ** 2


@pytest.mark.parametrize("case", ["tactile_last", "hand_three_steps", "mixed_steps"])
def test_structured_posterior_matches_dense(fitted, case):
    """Branches: m >= r and each channel once (tactile at the last step), m < r and channels
    at several steps (hand), groups at their own steps (the stacked observation)."""
    model, demos = fitted
    raw = demos[7]
    scale, offset = model.scale.numpy(), model.offset.numpy()
    tac, hand = list(range(30)), list(range(30, 35))
    if case == "tactile_last":
        obs, at = {"tactile": raw[-1, :30] * 1.1}, -1
        rows = [(c, T - 1) for c in tac]
    elif case == "hand_three_steps":
        steps = [3, 10, 20]
        obs, at = {"hand": raw[steps][:, 30:35]}, steps
        rows = [(c, t) for t in steps for c in hand]
    else:
        obs = {"tactile": raw[-1, :30], "hand": raw[[0, 5]][:, 30:35]}
        at = {"tactile": -1, "hand": [0, 5]}
        rows = [(c, T - 1) for c in tac] + [(c, t) for t in (0, 5) for c in hand]
    post = model.condition(obs, at=at)
    y = np.array([(float(raw[t, c]) * (1.1 if case == "tactile_last" else 1.0) - offset[c])
                  / scale[c] for c, t in rows])
    noise = np.array([NOISE["tactile"] if c < 30 else NOISE["hand"] for c, _ in rows])
    comp, mean, var = _dense_reference(model, rows, y, noise)
    assert int(post.component) == comp
    got_mean, got_var = _normalised(model, post)
    np.testing.assert_allclose(got_mean, mean, atol=1e-9)
    np.testing.assert_allclose(got_var, var, rtol=1e-8, atol=1e-12)


def test_structured_posterior_with_context_matches_dense():
    demos = _demos(seed=1)
    g = torch.Generator().manual_seed(5)
    ctx = torch.randn(demos.shape[0], 2, generator=g, dtype=torch.float64) + \
        demos[:, -1, :2]                                      # correlated with the demos
    model = _model(context={"object": 2}, context_noise={"object": 1e-4}).fit(
        demos, context={"object": ctx})
    raw = demos[3]
    post = model.condition({"tactile": raw[-1, :30]}, at=-1, context={"object": ctx[3]})
    scale, offset = model.scale.numpy(), model.offset.numpy()
    rows = [(c, T - 1) for c in range(30)]
    y_traj = [(float(raw[-1, c]) - offset[c]) / scale[c] for c in range(30)]
    ctx_y = ((ctx[3] - model.ctx_offset) / model.ctx_scale).numpy()
    ctx_noise = (1e-4 / model.ctx_scale ** 2).numpy()
    comp, mean, var = _dense_reference(model, rows, np.concatenate([y_traj, ctx_y]),
                                       np.full(30, NOISE["tactile"]), [0, 1], ctx_noise)
    assert int(post.component) == comp
    got_mean, got_var = _normalised(model, post)
    np.testing.assert_allclose(got_mean, mean, atol=1e-9)
    np.testing.assert_allclose(got_var, var, rtol=1e-8, atol=1e-12)


def test_variance_is_computed_only_when_read_and_once_per_component(fitted, monkeypatch):
    model, demos = fitted
    calls = []
    original = cond.MixtureConditioning._variance_reduction

    def counting(self, component, *args):
        calls.append(component)
        return original(self, component, *args)
    monkeypatch.setattr(cond.MixtureConditioning, "_variance_reduction", counting)
    targets = demos[:6, -1, :30]
    post = model.condition({"tactile": targets}, at=-2)    # a layout not conditioned on before
    post.mean
    assert calls == [] and callable(post._variance)
    var = post.variance
    assert not callable(post._variance) and post.variance is var
    assert len(calls) == len(set(post.component.tolist()))  # one per component, not per target
    again = model.condition({"tactile": targets[:2]}, at=-2).variance
    assert len(calls) == len(set(post.component.tolist()))  # the layout's reductions are kept
    for i in range(6):
        one = model.condition({"tactile": targets[i]}, at=-2)
        torch.testing.assert_close(post.mean[i], one.mean, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(var[i], one.variance, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(again, var[:2], rtol=0, atol=0)


def test_refit_replaces_the_cached_layouts():
    first, second = _demos(seed=2), _demos(seed=3)
    model = _model().fit(first)
    target = {"tactile": second[0, -1, :30]}
    model.condition(target).variance                          # cache the layout
    model.fit(second)
    fresh = _model().fit(second)
    a, b = model.condition(target), fresh.condition(target)
    torch.testing.assert_close(a.mean, b.mean, rtol=0, atol=0)
    torch.testing.assert_close(a.variance, b.variance, rtol=0, atol=0)


def test_observation_operator_transpose_against_dense(fitted):
    """H^T v and H U read off Psi U against the dense H of both observation operators."""
    model, demos = fitted
    g = torch.Generator().manual_seed(0)
    for at in ([2, 9], {"tactile": [2, 9], "hand": 4}):
        obs_in = {"tactile": demos[:1, [2, 9], :30], "hand": demos[:1, 4, 30:35]
                  if isinstance(at, dict) else demos[:1, [2, 9], 30:35]}
        obs, _, _ = model.observation(obs_in, at=at)
        h = obs.transpose_dense().T
        v = torch.randn(3, obs.size, generator=g, dtype=torch.float64)
        torch.testing.assert_close(obs.transpose_apply(v), v @ h, rtol=1e-12, atol=1e-12)
        a = cond.trajectory_factor(model.basis, model.factor, model.num_channels)
        hu = obs.project_traj_factor(a) if isinstance(obs, cond.ObservationModel) else \
            obs.project_traj_factor(a, model.factor)
        torch.testing.assert_close(hu, h @ model.factor, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("r, m", [(7, 7), (7, 3), (40, 40), (40, 9)])
def test_quadratic_forms_of_rows_and_columns_match_einsum(r, m):
    """diag(X Q X^T) and diag(X W W^T X^T) from X's rows and from its columns, over several
    cache blocks (n well above either function's block), against a plain einsum."""
    g = torch.Generator().manual_seed(r + m)
    n = 3 * ((1 << 16) // r) + 5
    x = torch.randn(n, r, generator=g, dtype=torch.float64)
    w = torch.randn(r, m, generator=g, dtype=torch.float64)
    q = torch.randn(r, r, generator=g, dtype=torch.float64)         # not symmetric
    want_q = torch.einsum("ni,ij,nj->n", x, q, x)
    want_w = torch.einsum("ni,ij,nj->n", x, w @ w.T, x)
    cols = x.T.contiguous()
    for got in (cond.row_quadratic(x, q), cond.column_quadratic(cols, q)):
        torch.testing.assert_close(got, want_q, rtol=1e-12, atol=1e-10)
    for got in (cond.row_quadratic(x, w, square=True), cond.column_quadratic(cols, w, True)):
        torch.testing.assert_close(got, want_w, rtol=1e-12, atol=1e-10)
