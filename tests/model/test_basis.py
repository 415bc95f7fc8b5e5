"""Basis functions, phase resampling and basis weights (section II-B) against numpy."""
from __future__ import annotations

import numpy as np
import torch

from tacpromp_torch.basis import fit_weights, gaussian_basis, phase, resample


def test_basis_is_normalised_and_weights_match_numpy_lstsq():
    phi = gaussian_basis(phase(60), 10)
    assert torch.allclose(phi.sum(-1), torch.ones(60, dtype=torch.float64))
    y = torch.randn(5, 60, 4, dtype=torch.float64)
    lam = 1e-3
    w = fit_weights(y, phi, lam)                       # (N, D, K)
    a = np.vstack([phi.numpy(), np.sqrt(lam) * np.eye(10)])
    for n in range(5):
        for d in range(4):
            rhs = np.concatenate([y[n, :, d].numpy(), np.zeros(10)])
            ref = np.linalg.lstsq(a, rhs, rcond=None)[0]
            np.testing.assert_allclose(w[n, d].numpy(), ref, rtol=1e-7, atol=1e-9)


def test_resample_maps_demos_of_different_length_to_phase():
    a = torch.linspace(0, 1, 17, dtype=torch.float64)[:, None].repeat(1, 2)
    b = torch.linspace(0, 1, 301, dtype=torch.float64)[:, None].repeat(1, 2)
    out = resample([a, b], 50)
    ref = torch.linspace(0, 1, 50, dtype=torch.float64)
    assert torch.allclose(out[0, :, 0], ref) and torch.allclose(out[1, :, 1], ref)
