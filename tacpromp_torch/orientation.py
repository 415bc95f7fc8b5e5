"""Unit quaternions of the arm pose, order (w, x, y, z) everywhere in this project."""
from __future__ import annotations

import torch
from torch import Tensor


def make_sign_consistent(q: Tensor, reference: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Choose signs of quaternions (N, T, 4) so that q and -q (the same rotation) do not mix.

    Along each demo consecutive quaternions are put in the same hemisphere. Then each demo as a
    whole takes the sign that agrees with the most similar final orientation seen so far: with
    ``reference`` (M, 4) given, the nearest of those (e.g. the training demos'); otherwise the
    nearest of the demos before it (the first demo's final quaternion taken with w >= 0). Demos of
    one grasp thus share a sign even when two grasps are rotated ~180 deg apart, where a single
    global reference would split a grasp between q and -q.

    Returns the aligned quaternions and the aligned final quaternions (N, 4), a reference for
    later demos.
    """
    dots = (q[:, 1:] * q[:, :-1]).sum(-1)
    step_sign = torch.where(dots < 0, -1.0, 1.0).to(q.dtype)
    sign = torch.cat([torch.ones_like(step_sign[:, :1]), torch.cumprod(step_sign, dim=1)], dim=1)
    q = q * sign[..., None]
    finals = q[:, -1]
    demo_sign = torch.ones(q.shape[0], dtype=q.dtype, device=q.device)
    if reference is not None:
        d = finals @ reference.to(q).T                                    # (N, M)
        nearest = d.gather(1, d.abs().argmax(1, keepdim=True))[:, 0]
        demo_sign = torch.where(nearest < 0, -1.0, 1.0).to(q.dtype)
    else:
        demo_sign[0] = -1.0 if float(finals[0, 0]) < 0 else 1.0
        for i in range(1, q.shape[0]):
            d = (finals[:i] * demo_sign[:i, None]) @ finals[i]
            demo_sign[i] = -1.0 if float(d[d.abs().argmax()]) < 0 else 1.0
    q = q * demo_sign[:, None, None]
    return q, q[:, -1]


def normalize(q: Tensor, eps: float = 1e-12) -> Tensor:
    """Project (..., 4) onto unit quaternions (the posterior mean is not unit, section III-A.3)."""
    return q / q.norm(dim=-1, keepdim=True).clamp_min(eps)


def geodesic_angle(q1: Tensor, q2: Tensor) -> Tensor:
    """Rotation angle [rad] between unit quaternions (..., 4): 2 acos |<q1, q2>|."""
    dot = (normalize(q1) * normalize(q2)).sum(-1).abs().clamp(max=1.0)
    return 2.0 * torch.acos(dot)
