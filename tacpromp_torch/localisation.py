"""Covariance localisation in phase: a taper on the weight covariances of a fitted mixture.

Each component's weight covariance is estimated from the few demonstrations of one interaction
(~8-20 here), so it carries correlations between distant parts of the motion that are sampling
noise: within an interaction the scripted demonstrator draws the start pose independently of
the grasp, yet with 20 demos and 12 start values the fitted covariance regresses the grasp on
the start, and conditioning on the robot's start state moves the predicted grasp (measured on
the train splits: docs/results.md, *Covariance localisation in the `+start` rows*). Ensemble Kalman
filters meet the same problem with covariances estimated from a few ensemble members and solve
it by *localisation*: the sample covariance is multiplied entry by entry (a Schur product) by a
compactly supported correlation function of the distance between the two variables (Houtekamer
& Mitchell, Mon. Weather Rev. 129, 2001; Hamill, Whitaker & Snyder, Mon. Weather Rev. 129,
2001), usually the fifth-order piecewise rational function of Gaspari & Cohn (Q. J. R.
Meteorol. Soc. 125, 1999, eq. 4.10). Here the distance between two weights is the phase distance between the centres of
their basis functions, whatever their channels: a weight's correlations with weights whose
centres lie closer than ``half_width`` in phase are kept almost whole, they fall off beyond it
and vanish beyond ``2 * half_width``.

The taper is a correlation matrix (positive semi-definite with unit diagonal), so by the Schur
product theorem the tapered covariance of a positive definite covariance stays positive
definite, and every variance is kept. Localisation changes the prior and so everything
conditioned on it, eq. (10) included: it is a regulariser of the fitted covariances, not a
property of the data.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor


def gaspari_cohn(r: Tensor) -> Tensor:
    """The compactly supported correlation function of Gaspari & Cohn (1999, eq. 4.10) at
    distances ``r`` in units of its half-width: 1 at 0, 5/24 at 1, 0 from 2 on."""
    r = r.abs()
    inner = -0.25 * r ** 5 + 0.5 * r ** 4 + 0.625 * r ** 3 - 5.0 / 3.0 * r ** 2 + 1.0
    safe = torch.where(r > 0, r, torch.ones_like(r))
    outer = r ** 5 / 12.0 - 0.5 * r ** 4 + 0.625 * r ** 3 + 5.0 / 3.0 * r ** 2 - 5.0 * r + \
        4.0 - 2.0 / (3.0 * safe)
    return torch.where(r <= 1, inner, torch.where(r < 2, outer, torch.zeros_like(r)))


def check_half_width(half_width) -> float:
    """``half_width`` as a float, or a ValueError naming what is wrong with it."""
    if isinstance(half_width, bool) or not isinstance(half_width, (int, float)) or \
            not math.isfinite(half_width) or half_width <= 0:
        raise ValueError(f"the localisation half-width must be a positive finite number (in "
                         f"phase units, 0-1 spans the motion), got {half_width!r}")
    return float(half_width)


def phase_taper(num_basis: int, num_channels: int, half_width: float, *,
                context_size: int = 0, context_phase: float = 1.0,
                dtype=torch.float64, device=None) -> Tensor:
    """The (P + c, P + c) taper, P = num_channels * num_basis, of weights ordered channel-major
    (as the model's weight vector), then ``context_size`` context values: entry (i, j) is
    :func:`gaspari_cohn` of the phase distance between the basis centres of weights i and j
    (evenly spaced over [0, 1], as ``gaussian_basis``) divided by ``half_width``; the context
    values sit at phase ``context_phase`` (1: the grasp), so they stay correlated with each other
    and with the weights near that phase only. A correlation function evaluated at points: the
    taper is positive semi-definite with unit diagonal."""
    half_width = check_half_width(half_width)
    if isinstance(context_phase, bool) or not isinstance(context_phase, (int, float)) or \
            not 0 <= context_phase <= 1:
        raise ValueError(f"context_phase must be a phase in [0, 1], got {context_phase!r}")
    centres = torch.linspace(0.0, 1.0, num_basis, dtype=dtype, device=device).repeat(num_channels)
    if context_size:
        centres = torch.cat([centres, torch.full((context_size,), float(context_phase),
                                                 dtype=dtype, device=device)])
    return gaspari_cohn((centres[:, None] - centres[None, :]) / half_width)


def localised_covariances(factor: Tensor, core: Tensor, sigma2: Tensor, taper: Tensor
                          ) -> Tensor:
    """The dense tapered covariances taper * (U C_d U^T + sigma2 (I - U U^T)) (C, P, P) of
    span-form components (``factor`` U (P, r), ``core`` (C, r, r))."""
    p = factor.shape[0]
    eye = torch.eye(p, dtype=factor.dtype, device=factor.device)
    dense = factor @ core @ factor.T + sigma2 * (eye - factor @ factor.T)
    out = taper * dense
    return 0.5 * (out + out.transpose(-1, -2))


def block_diagonal_variance(basis: Tensor, covs: Tensor, num_channels: int) -> Tensor:
    """Per-step variance diag(Phi Sigma_dd Phi^T) (C, T, D) of every channel d of dense weight
    covariances ``covs`` (C, P [+ c], P [+ c]): only the channels' own K x K blocks are read."""
    k = basis.shape[1]
    c = covs.shape[0]
    p = num_channels * k
    blocks = covs[:, :p, :p].reshape(c, num_channels, k, num_channels, k).diagonal(dim1=1,
                                                                                   dim2=3)
    blocks = blocks.permute(0, 3, 1, 2)                                  # (C, D, K, K)
    return torch.einsum("tk,cdkl,tl->ctd", basis, blocks, basis)
