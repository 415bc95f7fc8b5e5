"""Phase, normalised Gaussian basis functions and basis weights (paper section II-B, eq. 2).

The block-diagonal Psi_t of eq. (2) is never formed: every channel shares one (T, K) basis matrix
``Phi`` and the weights of a demonstration are stored as a (D, K) array, flattened channel-major
into the stacked weight vector w = [w_1, ..., w_D] of eq. (4).
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor


def phase(num_steps: int, *, device=None, dtype=torch.float64) -> Tensor:
    """Phase z in [0, 1] at ``num_steps`` evenly spaced steps: (T,)."""
    return torch.linspace(0.0, 1.0, num_steps, device=device, dtype=dtype)


def gaussian_basis(z: Tensor, num_basis: int, width: float | None = None) -> Tensor:
    """Normalised Gaussian basis functions evaluated at phases ``z`` (T,): returns (T, K).

    Centres are evenly spaced over [0, 1]; ``width`` is the standard deviation of each Gaussian
    in phase units, by default the spacing between centres.
    """
    if num_basis < 1:
        raise ValueError(f"num_basis must be >= 1, got {num_basis}")
    centres = torch.linspace(0.0, 1.0, num_basis, device=z.device, dtype=z.dtype)
    if width is None:
        width = 1.0 / max(num_basis - 1, 1)
    if width <= 0:
        raise ValueError(f"basis width must be positive, got {width}")
    logits = -0.5 * ((z[:, None] - centres[None, :]) / width) ** 2
    # Normalising in log space keeps far-off phases finite (no 0/0). Entries below 1e-30 are set
    # to zero: they are 14 orders below float64 resolution of a row that sums to one, and left
    # in they become subnormal numbers in products, which slow conditioning down several-fold.
    phi = torch.softmax(logits, dim=-1)
    return torch.where(phi < 1e-30, torch.zeros_like(phi), phi)


def resample(demos: Sequence[Tensor] | Tensor, num_steps: int) -> Tensor:
    """Map each demo (T_i, D) to phase [0, 1] and resample it linearly to ``num_steps``: (N, T, D)."""
    if isinstance(demos, Tensor) and demos.ndim == 3 and demos.shape[1] == num_steps:
        return demos
    if all(d.shape[0] == num_steps for d in demos):
        return torch.stack(list(demos))
    out = []
    for demo in demos:
        t_i = demo.shape[0]
        pos = torch.linspace(0.0, t_i - 1, num_steps, device=demo.device, dtype=torch.float64)
        lo = pos.floor().long().clamp(max=t_i - 2)
        frac = (pos - lo).to(demo.dtype)[:, None]
        out.append(demo[lo] * (1 - frac) + demo[lo + 1] * frac)
    return torch.stack(out)


def fit_weights(trajectories: Tensor, basis: Tensor, ridge: float) -> Tensor:
    """Regularised least squares weights, batched over demos and channels in one solve.

    ``trajectories`` (N, T, D), ``basis`` (T, K) -> weights (N, D, K) with
    w = (Phi^T Phi + ridge I)^-1 Phi^T y for every demo and channel (section II-B).
    """
    k = basis.shape[1]
    gram = basis.T @ basis + ridge * torch.eye(k, device=basis.device, dtype=basis.dtype)
    chol = torch.linalg.cholesky(gram)
    # the solve on the basis once, (K, T), rather than on every demo and channel, (K, N D);
    # then one GEMM over all demos and channels (twice as fast on CPU as N batched ones)
    proj = torch.cholesky_solve(basis.T, chol)
    n, t, d = trajectories.shape
    sol = proj @ trajectories.permute(1, 0, 2).reshape(t, n * d)            # (K, N D)
    return sol.view(k, n, d).permute(1, 2, 0)                               # (N, D, K)


def trajectories_from_weights(weights: Tensor, basis: Tensor) -> Tensor:
    """Mean trajectory Psi w for weights (..., D, K) and basis (T, K): (..., T, D)."""
    return torch.einsum("tk,...dk->...td", basis, weights)
