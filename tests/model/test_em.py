"""The EM of em.py (eqs. 8-9) against scikit-learn, and the properties the fits rely on."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from tacpromp_torch import TacProMPMixture
from tacpromp_torch.em import fit_gmm
from tacpromp_torch.synthetic import multimodal_demos


@pytest.mark.filterwarnings("ignore::sklearn.exceptions.ConvergenceWarning")
def test_em_matches_sklearn_gaussian_mixture():
    from sklearn.mixture import GaussianMixture
    g = torch.Generator().manual_seed(0)
    centres = torch.tensor([[0., 0, 0], [4, 0, 1], [0, 5, -2]], dtype=torch.float64)
    labels = torch.arange(3).repeat_interleave(80)
    x = centres[labels] + torch.randn(240, 3, generator=g, dtype=torch.float64) * \
        torch.tensor([1.0, 0.5, 1.5], dtype=torch.float64)
    init = torch.nn.functional.one_hot((labels + (torch.arange(240) % 7 == 0)) % 3, 3)
    init = init.to(torch.float64)
    # tol=0: both run exactly 40 iterations (their stopping rules differ)
    ours = fit_gmm(x[None], None, 3, cov_model="full", reg=1e-6, max_iter=40, tol=0.0,
                   init_resp=init[None])
    xn, rn = x.numpy(), init.numpy()
    nk = rn.sum(0)
    means0 = rn.T @ xn / nk[:, None]
    covs0 = np.stack([((rn[:, k, None] * (xn - means0[k])).T @ (xn - means0[k])) / nk[k]
                      + 1e-6 * np.eye(3) for k in range(3)])
    sk = GaussianMixture(3, covariance_type="full", reg_covar=1e-6, tol=0.0, max_iter=40,
                         weights_init=nk / 240, means_init=means0,
                         precisions_init=np.linalg.inv(covs0)).fit(xn)
    np.testing.assert_allclose(ours.means[0].numpy(), sk.means_, atol=1e-6)
    np.testing.assert_allclose(ours.covs[0].numpy(), sk.covariances_, atol=1e-6)
    np.testing.assert_allclose(ours.log_weights[0].exp().numpy(), sk.weights_, atol=1e-6)
    assert float(ours.log_likelihood[0]) == pytest.approx(sk.score(xn), abs=1e-6)


def test_em_is_deterministic_under_a_seed():
    demos, _, _ = multimodal_demos(6, 3, seed=3)
    a = TacProMPMixture(4, num_basis=10, num_steps=50, seed=7).fit(demos)
    b = TacProMPMixture(4, num_basis=10, num_steps=50, seed=7).fit(demos)
    assert torch.equal(a.mean, b.mean) and torch.equal(a.core, b.core)


def _weight_coordinates():
    """Span coordinates (1, N, r) and restart features (1, N, f) of 18 synthetic demos."""
    model = TacProMPMixture(3, num_basis=10, num_steps=50, seed=0)
    data = model.prepare_fit(multimodal_demos(6, 3, seed=1)[0])
    return model, data


def test_statistics_of_disjoint_demo_sets_add_up_to_those_of_all_demos():
    """What the Lightning module relies on to sum statistics over batches and processes."""
    model, data = _weight_coordinates()
    state = model.start_em(data)
    n = data.span.z.shape[0]
    whole = state.statistics()
    parts = state.zero_statistics() + state.statistics(torch.arange(0, n, 2)) + \
        state.statistics(torch.arange(1, n, 2))
    assert torch.equal(parts.loglik, whole.loglik)
    for a, b in zip(parts.fields()[:3], whole.fields()[:3]):
        assert torch.allclose(a, b, rtol=1e-12, atol=1e-12)


def test_one_component_is_its_closed_form_after_one_iteration():
    model, data = _weight_coordinates()
    z = data.span.z
    gmm = fit_gmm(z[None], None, 1, reg=1e-6)
    assert gmm.n_iter == 1 and gmm.history.shape == (1, 1)
    centred = z - z.mean(0)
    cov = centred.T @ centred / z.shape[0] + 1e-6 * torch.eye(z.shape[1], dtype=z.dtype)
    assert torch.allclose(gmm.means[0, 0], z.mean(0), atol=1e-12)
    assert torch.allclose(gmm.covs[0, 0], cov, atol=1e-12)
    assert float(gmm.log_likelihood[0]) == float(gmm.history[0, 0])


def test_em_history_is_that_of_the_chosen_restart_and_ends_at_its_log_likelihood():
    model, data = _weight_coordinates()
    state = model.start_em(data).run()
    gmm = state.result()
    assert state.history.shape[1] == 2 * model.n_init      # k-means++ on weights and features
    assert gmm.history.shape == (gmm.n_iter, 1)
    assert not bool((gmm.history.diff(dim=0) < -1e-9).any())   # EM never lowers it
    assert float(gmm.history[-1, 0]) == pytest.approx(float(gmm.log_likelihood[0]), abs=1e-6)


def _overlapping(seed):
    g = torch.Generator().manual_seed(seed)
    z = torch.randn(1, 40, 6, generator=g, dtype=torch.float64) * \
        torch.linspace(0.3, 2, 6, dtype=torch.float64)
    z[0, :20, 0] += 2.0
    return z


@pytest.mark.parametrize("cov, slack", [("tied", 1e-12), ("full", 1e-5)])
def test_maximum_likelihood_covariance_models_never_lower_the_log_likelihood(cov, slack):
    """EM of "tied" (and of "full", up to its diagonal loading reg) increases the likelihood."""
    from tacpromp_torch.em import EMSettings, EMState
    for seed in range(5):
        state = EMState(EMSettings(3, cov, 1e-6, 4.0, 1e-10, 200)).start(
            _overlapping(seed), None, n_init=3, seed=seed).run()
        h = state.history[:int(state.n_iter)]
        d = h.diff(dim=0)
        assert not bool((d[torch.isfinite(d)] < -slack * (1 + h.abs().max())).any())


def test_shrunk_covariance_is_not_an_em_of_the_likelihood():
    """What the docstring of em.py states: the shrinkage M-step may lower the likelihood."""
    from tacpromp_torch.em import EMSettings, EMState
    drops = 0
    for seed in range(5):
        state = EMState(EMSettings(3, "shrunk", 1e-6, 4.0, 1e-10, 200)).start(
            _overlapping(seed), None, n_init=3, seed=seed).run()
        d = state.history[:int(state.n_iter)].diff(dim=0)
        drops += int((d[torch.isfinite(d)] < -1e-9).sum())
    assert drops > 0


@pytest.mark.parametrize("cov", ["full", "tied", "shrunk"])
def test_diagonal_m_step_is_the_diagonal_of_the_m_step(cov):
    """What the fixed-point stop compares must be what the M-step would return."""
    from tacpromp_torch.em import EMSettings, diagonal_m_step, sufficient_stats
    z = _overlapping(1)
    g = torch.Generator().manual_seed(1)
    resp = torch.softmax(torch.randn(1, 40, 3, generator=g, dtype=torch.float64), -1)
    nk, sz, szz = sufficient_stats(z, resp)
    n = torch.full((1,), 40.0, dtype=torch.float64)
    settings = EMSettings(3, cov)
    full = settings.m_step(nk, sz, szz, n)
    lw, mu, var = diagonal_m_step(nk, sz, torch.einsum("bnd,bnr->bdr", resp, z * z), n, settings)
    assert torch.allclose(lw, full.log_weights, atol=1e-12)
    assert torch.allclose(mu, full.means, atol=1e-12)
    assert torch.allclose(var, full.covs.diagonal(dim1=-2, dim2=-1), atol=1e-12)


def test_inverse_cdf_draws_by_weight_and_never_a_zero_weight():
    from tacpromp_torch.em import inverse_cdf
    w = torch.tensor([[0.0, 1.0, 0.0, 3.0], [0.0, 0.0, 0.0, 2.0]], dtype=torch.float64)
    for u, want in ((0.0, [1, 3]), (0.2, [1, 3]), (0.26, [3, 3]), (0.999999, [3, 3])):
        assert inverse_cdf(w, torch.full((2,), u, dtype=torch.float64)).tolist() == want


def test_kmeans_plusplus_seeds_one_centre_in_each_far_cluster():
    from tacpromp_torch.em import kmeans_plusplus
    g = torch.Generator().manual_seed(0)
    centres = torch.tensor([[0.0, 0.0], [100.0, 0.0], [0.0, 100.0]], dtype=torch.float64)
    z = (centres.repeat_interleave(10, 0) +
         torch.randn(30, 2, generator=g, dtype=torch.float64))[None].repeat(20, 1, 1)
    u = torch.rand(20, 3, generator=g, dtype=torch.float64)
    seeds = kmeans_plusplus(z, torch.ones(20, 30, dtype=torch.float64), 3, u)   # (20, 3, 2)
    cluster = torch.cdist(seeds, centres[None].expand(20, -1, -1)).argmin(-1)
    assert all(len(set(c.tolist())) == 3 for c in cluster)


def test_a_masked_fit_equals_the_fit_of_the_unmasked_demos():
    from tacpromp_torch.em import fit_gmm
    z = _overlapping(2)
    keep = torch.arange(40) % 4 != 0
    init = torch.nn.functional.one_hot(torch.arange(40) % 3, 3).to(torch.float64)
    a = fit_gmm(z, keep[None], 3, init_resp=init[None], max_iter=20)
    b = fit_gmm(z[:, keep], None, 3, init_resp=init[None, keep], max_iter=20)
    assert torch.allclose(a.means, b.means, atol=1e-10)
    assert torch.allclose(a.covs, b.covs, atol=1e-10)
    assert float(a.log_likelihood[0]) == pytest.approx(float(b.log_likelihood[0]), abs=1e-10)
    assert torch.allclose(a.history, b.history, atol=1e-10, equal_nan=True)


@pytest.mark.parametrize("cov", ["shrunk", "full", "tied"])
def test_hard_start_m_step_matches_the_textbook_formulas(cov):
    """The M-step of hard (k-means) responsibilities, including an empty component and demos
    left out by the mask, against per-component sample covariances computed with numpy:
    S_d = the biased covariance of d's members, S_pool = sum_d n_d S_d / n."""
    from tacpromp_torch.em import EMSettings, hard_m_step
    g = torch.Generator().manual_seed(3)
    b, n, r, d, kappa, reg = 3, 25, 6, 5, 4.0, 1e-3
    z = torch.randn(b, n, r, generator=g, dtype=torch.float64)
    mask = torch.rand(b, n, generator=g) > 0.2
    labels = torch.randint(0, d - 1, (b, n), generator=g)      # component d - 1 stays empty
    labels[:, :4] = torch.tensor([0, 1, 2, 3])
    mask[:, :4] = True
    resp = torch.nn.functional.one_hot(labels, d).to(torch.float64) * mask[..., None]
    got = hard_m_step(z, resp, mask.sum(-1).to(torch.float64), EMSettings(d, cov, reg, kappa))
    for f in range(b):
        x, lab, m = z[f].numpy(), labels[f].numpy(), mask[f].numpy()
        members = [x[m & (lab == c)] for c in range(d)]
        counts = np.array([len(p) for p in members], dtype=float)
        means = np.stack([p.mean(0) if len(p) else np.zeros(r) for p in members])
        scatter = np.stack([(p - p.mean(0)).T @ (p - p.mean(0)) if len(p) else np.zeros((r, r))
                            for p in members])                       # n_d S_d
        pooled = scatter.sum(0) / m.sum()
        if cov == "full":
            want = np.stack([s / max(c, 1e-6) for s, c in zip(scatter, counts)])
        elif cov == "tied":
            want = np.broadcast_to(pooled, scatter.shape)
        else:
            want = np.stack([(s + kappa * pooled) / (c + kappa) for s, c in zip(scatter, counts)])
        want = want + reg * np.eye(r)
        weights = np.maximum(counts, 1e-6) / np.maximum(counts, 1e-6).sum()
        np.testing.assert_allclose(got.covs[f].numpy(), want, rtol=0, atol=1e-12)
        np.testing.assert_allclose(got.means[f].numpy(), means, rtol=0, atol=1e-12)
        np.testing.assert_allclose(got.log_weights[f].exp().numpy(), weights, rtol=1e-12)
