"""Arm poses relative to a frame that blends from the world into a planar object frame.

A planar object pose is (x [m], y [m], yaw [rad]) in the world frame. At phase s the arm pose
(p (3,), q (4,) wxyz) is expressed in the frame F(alpha) with origin alpha * (x, y, 0) and yaw
alpha * yaw, alpha = alpha(s) a smooth ramp from 0 (world frame, the start: the transit starts
where the robot is) to 1 (object frame, the approach and the grasp):

    p_rel = Rz(-alpha yaw) (p - alpha [x, y, 0]),      q_rel = qz(-alpha yaw) * q,

with qz(a) = (cos a/2, 0, 0, sin a/2) and * the Hamilton product. The inverse is
p = Rz(alpha yaw) p_rel + alpha [x, y, 0], q = qz(alpha yaw) * q_rel, exact for any pose. Both are
linear in (p, q) for a fixed pose, with the Jacobian blockdiag(Rz(alpha yaw), L(qz(alpha yaw)))
(L(a) the 4 x 4 orthogonal matrix of a * .), which maps covariances between the frames.
"""
from __future__ import annotations

import torch
from torch import Tensor


def ramp(s: Tensor, start: float, end: float) -> Tensor:
    """alpha(s): 0 up to phase ``start``, 1 from ``end`` on, smoothstep 3u^2 - 2u^3 between
    (continuous with a continuous derivative)."""
    u = ((s - start) / (end - start)).clamp(0.0, 1.0)
    return u * u * (3 - 2 * u)


def quat_multiply(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product a * b of (..., 4) quaternions (w, x, y, z)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz,
                        aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx,
                        aw * bz + ax * by - ay * bx + az * bw], -1)


def frame_jacobian(angle: Tensor) -> Tensor:
    """The 7 x 7 matrix blockdiag(Rz(angle), L(qz(angle))) (..., 7, 7): (p, q) in a frame rotated
    by ``angle`` about z -> (p, q) in the parent frame (translation aside)."""
    c, s = angle.cos(), angle.sin()
    ch, sh = (angle / 2).cos(), (angle / 2).sin()
    z, o = torch.zeros_like(c), torch.ones_like(c)
    rows = [[c, -s, z, z, z, z, z],
            [s, c, z, z, z, z, z],
            [z, z, o, z, z, z, z],
            # L(qz) for qz = (ch, 0, 0, sh): qz * q
            [z, z, z, ch, z, z, -sh],
            [z, z, z, z, ch, -sh, z],
            [z, z, z, z, sh, ch, z],
            [z, z, z, sh, z, z, ch]]
    return torch.stack([torch.stack(r, -1) for r in rows], -2)


def to_frame(pose7: Tensor, frame: Tensor, alpha: Tensor) -> Tensor:
    """World arm poses (..., 7) (p, q wxyz) -> relative to F(alpha) of the planar pose ``frame``
    (..., 3) = (x, y, yaw [rad]); ``alpha`` broadcasts with (...)."""
    angle = -alpha * frame[..., 2]
    shift = torch.stack([frame[..., 0], frame[..., 1], torch.zeros_like(frame[..., 0])], -1)
    p = pose7[..., :3] - alpha[..., None] * shift
    c, s = angle.cos(), angle.sin()
    p = torch.stack([c * p[..., 0] - s * p[..., 1], s * p[..., 0] + c * p[..., 1], p[..., 2]], -1)
    qz = torch.stack([(angle / 2).cos(), torch.zeros_like(angle), torch.zeros_like(angle),
                      (angle / 2).sin()], -1)
    return torch.cat([p, quat_multiply(qz, pose7[..., 3:7])], -1)


def from_frame(pose7: Tensor, frame: Tensor, alpha: Tensor) -> Tensor:
    """The inverse of :func:`to_frame`: relative arm poses (..., 7) -> world."""
    angle = alpha * frame[..., 2]
    shift = torch.stack([frame[..., 0], frame[..., 1], torch.zeros_like(frame[..., 0])], -1)
    c, s = angle.cos(), angle.sin()
    p = pose7[..., :3]
    p = torch.stack([c * p[..., 0] - s * p[..., 1], s * p[..., 0] + c * p[..., 1], p[..., 2]], -1)
    p = p + alpha[..., None] * shift
    qz = torch.stack([(angle / 2).cos(), torch.zeros_like(angle), torch.zeros_like(angle),
                      (angle / 2).sin()], -1)
    return torch.cat([p, quat_multiply(qz, pose7[..., 3:7])], -1)


def nearest_object(position: Tensor, poses: Tensor) -> Tensor:
    """Index of the object nearest (in x, y) to each position (N, 3) among poses (N, M, 3): (N,)
    long."""
    d = ((poses[..., :2] - position[:, None, :2]) ** 2).sum(-1)
    return d.argmin(-1)
