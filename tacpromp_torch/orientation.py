"""Unit quaternions of the arm pose, order (w, x, y, z) everywhere in this project."""
from __future__ import annotations

import torch
from torch import Tensor


def make_sign_consistent(q: Tensor, reference: Tensor | None = None) -> Tensor:
    """Choose signs of quaternions (N, T, 4) so that q and -q (the same rotation) do not mix.

    Along each demo consecutive quaternions are put in the same hemisphere; then each demo as a
    whole is flipped, if needed, to agree with ``reference`` (4,) (default: the first demo's
    final quaternion, taken with w >= 0).
    """
    dots = (q[:, 1:] * q[:, :-1]).sum(-1)
    step_sign = torch.where(dots < 0, -1.0, 1.0).to(q.dtype)
    sign = torch.cat([torch.ones_like(step_sign[:, :1]), torch.cumprod(step_sign, dim=1)], dim=1)
    q = q * sign[..., None]
    if reference is None:  # canonical: the first demo's final quaternion with w >= 0
        reference = q[0, -1] * torch.where(q[0, -1, 0] < 0, -1.0, 1.0).to(q.dtype)
    demo_sign = torch.where((q[:, -1] * reference).sum(-1) < 0, -1.0, 1.0).to(q.dtype)
    return q * demo_sign[:, None, None]


def normalize(q: Tensor, eps: float = 1e-12) -> Tensor:
    """Project (..., 4) onto unit quaternions (the posterior mean is not unit, section III-A.3)."""
    return q / q.norm(dim=-1, keepdim=True).clamp_min(eps)


def geodesic_angle(q1: Tensor, q2: Tensor) -> Tensor:
    """Rotation angle [rad] between unit quaternions (..., 4): 2 acos |<q1, q2>|."""
    dot = (normalize(q1) * normalize(q2)).sum(-1).abs().clamp(max=1.0)
    return 2.0 * torch.acos(dot)
