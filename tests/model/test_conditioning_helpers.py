"""The public eq. (10) / eq. (7) helpers of ``tacpromp_torch.conditioning`` that the model's own
structured path no longer calls (mahalanobis2, log_marginal, trajectory_variance_reduction),
checked against scipy and dense matrices on a random Gaussian prior over (D, K) weights."""
from __future__ import annotations

import numpy as np
import scipy.linalg
import scipy.stats
import torch

from tacpromp_torch import conditioning as cond


def _prior(seed=0, d=3, k=4, m=5, batch=()):
    rng = np.random.default_rng(seed)
    p = d * k
    a = rng.normal(size=batch + (p, p))
    sigma = a @ np.swapaxes(a, -1, -2) / p + 0.1 * np.eye(p)
    mu = rng.normal(size=batch + (p,))
    h = rng.normal(size=(m, p))
    noise = 0.05 + rng.random(m)
    s = h @ sigma @ h.T + np.diag(noise)
    moments = cond.Conditioned(torch.as_tensor(sigma @ h.T), torch.linalg.cholesky(
        torch.as_tensor(s)), torch.as_tensor(mu @ h.T))
    return rng, sigma, mu, h, s, moments


def test_mahalanobis_and_log_marginal_match_scipy():
    rng, sigma, mu, h, s, moments = _prior(batch=(2,))
    y = rng.normal(size=(2, 5))
    maha = cond.mahalanobis2(moments, torch.as_tensor(y)).numpy()
    logp = cond.log_marginal(moments, torch.as_tensor(y)).numpy()
    for c in range(2):
        innov = y[c] - h @ mu[c]
        np.testing.assert_allclose(maha[c], innov @ scipy.linalg.solve(s[c], innov), rtol=1e-10)
        ref = scipy.stats.multivariate_normal(h @ mu[c], s[c]).logpdf(y[c])
        np.testing.assert_allclose(logp[c], ref, rtol=1e-10)
    # the precomputed distance gives the same log density
    again = cond.log_marginal(moments, torch.as_tensor(y), torch.as_tensor(maha)).numpy()
    np.testing.assert_allclose(again, logp, rtol=1e-12)


def test_trajectory_variance_reduction_matches_dense_gain():
    d, k, t = 3, 4, 7
    rng, sigma, mu, h, s, moments = _prior(d=d, k=k, batch=(2,))
    basis = rng.random((t, k))
    got = cond.trajectory_variance_reduction(torch.as_tensor(basis), moments, d).numpy()
    assert got.shape == (2, t, d)
    for c in range(2):
        removed = sigma[c] @ h.T @ scipy.linalg.solve(s[c], h @ sigma[c])     # (P, P)
        for step in range(t):
            for ch in range(d):
                psi = np.zeros(d * k)                 # weights (D, K), channel-major
                psi[ch * k:(ch + 1) * k] = basis[step]
                np.testing.assert_allclose(got[c, step, ch], psi @ removed @ psi, rtol=1e-10,
                                           atol=1e-13)
