"""Fixtures of the model tests: small smooth demos, a fitted single primitive, multimodal
synthetic demos and dense references built from a model's buffers."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from tacpromp_torch import TacProMP
from tacpromp_torch.synthetic import multimodal_demos

from small_data import SMALL, SMALL_NOISE, _small_demos  # noqa: F401 (shared with test files)

torch.set_num_threads(1)
def _small_promp(**kwargs):
    """An unfitted TacProMP of the SMALL layout (8 basis functions, 40 steps)."""
    return TacProMP(SMALL, SMALL_NOISE, num_basis=8, num_steps=40, **kwargs)


@pytest.fixture
def small_demos():
    """Factory: ``small_demos(n=12, t=40, seed=0)`` -> (n, t, 12) demos of the SMALL layout."""
    return _small_demos


@pytest.fixture
def small_promp():
    """Factory: ``small_promp(**kwargs)`` -> an unfitted TacProMP of the SMALL layout."""
    return _small_promp


@pytest.fixture(scope="module")
def fitted_small():
    demos = _small_demos()
    return _small_promp().fit(demos), demos


@pytest.fixture(scope="module")
def multimodal():
    train, labels, _ = multimodal_demos(20, 3, seed=0)
    test, test_labels, _ = multimodal_demos(10, 3, seed=99)
    return train, labels, test, test_labels


def _dense_prior(model, comp=0):
    """Dense weight mean and covariance (numpy) built from the model's buffers."""
    u = model.factor.numpy()
    p = u.shape[0]
    cov = u @ model.core[comp].numpy() @ u.T + float(model.sigma2) * (np.eye(p) - u @ u.T)
    return model.mean[comp].numpy(), cov


def _block_basis(model):
    """Dense block-diagonal Psi of eq. (2): (T*D, D*K), rows t-major."""
    phi = model.basis.numpy()
    d, k = model.num_channels, phi.shape[1]
    # kron(phi, I_d) has columns ordered (k, d); weights are ordered (d, k).
    perm = np.zeros((k * d, d * k))
    for di in range(d):
        for ki in range(k):
            perm[ki * d + di, di * k + ki] = 1
    return np.kron(phi, np.eye(d)) @ perm


@pytest.fixture
def dense_prior():
    """``dense_prior(model, comp=0)`` -> (mean (P,), covariance (P, P)) as numpy arrays."""
    return _dense_prior


@pytest.fixture
def block_basis():
    """``block_basis(model)`` -> the dense Psi of eq. (2), (T*D, D*K)."""
    return _block_basis
