"""Rotations and unit quaternions, shared by the model, the simulated world and the application.

Quaternions are (w, x, y, z) everywhere in this project unless a name says xyzw (PyBullet's
order). Functions on quaternions and matrices take torch tensors or numpy arrays (anything
``numpy.asarray`` takes) and return the same kind; the batched ones work on (..., 4) and
(..., 3, 3). torch and numpy only.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor


def _as_tensor(x) -> tuple[Tensor, bool]:
    """(x as a tensor, whether it came as numpy): numpy input shares memory, float64."""
    if isinstance(x, Tensor):
        return x, False
    return torch.from_numpy(np.asarray(x, dtype=float)), True


def _back(x: Tensor, was_numpy: bool):
    return x.numpy() if was_numpy else x


def xyzw_to_wxyz(q):
    """(..., 4) (x, y, z, w) -> (w, x, y, z)."""
    q = q if isinstance(q, Tensor) else np.asarray(q, dtype=float)
    return q[..., [3, 0, 1, 2]]


def wxyz_to_xyzw(q):
    """(..., 4) (w, x, y, z) -> (x, y, z, w)."""
    q = q if isinstance(q, Tensor) else np.asarray(q, dtype=float)
    return q[..., [1, 2, 3, 0]]


def normalize(q: Tensor, eps: float = 1e-12) -> Tensor:
    """Project (..., 4) onto unit quaternions (the posterior mean is not unit, section III-A.3)."""
    return q / q.norm(dim=-1, keepdim=True).clamp_min(eps)


def geodesic_angle(q1: Tensor, q2: Tensor) -> Tensor:
    """Rotation angle [rad] between unit quaternions (..., 4): 2 acos |<q1, q2>|."""
    dot = (normalize(q1) * normalize(q2)).sum(-1).abs().clamp(max=1.0)
    return 2.0 * torch.acos(dot)


def make_continuous(q, reference=None):
    """Flip quaternion signs along time so that consecutive ones agree, (..., T, 4) -> same.

    Without ``reference`` the first quaternion keeps its sign; with ``reference`` (4,) each
    track as a whole takes the sign that puts its last quaternion in the reference's hemisphere.
    """
    t, was_numpy = _as_tensor(q)
    dots = (t[..., 1:, :] * t[..., :-1, :]).sum(-1)
    step = torch.where(dots < 0, -1.0, 1.0).to(t.dtype)
    sign = torch.cat([torch.ones_like(t[..., :1, 0]), torch.cumprod(step, dim=-1)], dim=-1)
    if reference is not None:
        ref = torch.as_tensor(np.asarray(reference, dtype=float) if not isinstance(
            reference, Tensor) else reference, dtype=t.dtype, device=t.device)
        last = (t[..., -1, :] * ref).sum(-1, keepdim=True) * sign[..., -1:]
        sign = sign * torch.where(last < 0, -1.0, 1.0).to(t.dtype)
    return _back(t * sign[..., None], was_numpy)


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
    q = make_continuous(q)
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


# ---- conversions (torch, batched; the formulas of pytorch3d's rotation_conversions) ----------
def quaternion_to_matrix(q):
    """(..., 4) quaternions (w, x, y, z), normalised here -> (..., 3, 3) rotation matrices."""
    if not isinstance(q, Tensor):
        return _quaternion_to_matrix_np(q)
    q, was_numpy = _as_tensor(q)
    q = q / q.norm(dim=-1, keepdim=True)
    r, i, j, k = torch.unbind(q, -1)
    two_s = 2.0 / (q * q).sum(-1)
    m = torch.stack((1 - two_s * (j * j + k * k), two_s * (i * j - k * r),
                     two_s * (i * k + j * r), two_s * (i * j + k * r),
                     1 - two_s * (i * i + k * k), two_s * (j * k - i * r),
                     two_s * (i * k - j * r), two_s * (j * k + i * r),
                     1 - two_s * (i * i + j * j)), -1)
    return _back(m.reshape(q.shape[:-1] + (3, 3)), was_numpy)


def _quaternion_to_matrix_np(q) -> np.ndarray:
    """(4,) -> (3, 3)."""
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _matrix_to_quaternion(R: Tensor) -> Tensor:
    """(..., 3, 3) -> (..., 4), either sign: the best-conditioned of the four candidates."""
    batch = R.shape[:-2]
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = torch.unbind(R.reshape(batch + (9,)), dim=-1)
    q_abs = torch.sqrt(torch.clamp(torch.stack([1.0 + m00 + m11 + m22, 1.0 + m00 - m11 - m22,
                                                1.0 - m00 + m11 - m22, 1.0 - m00 - m11 + m22],
                                               dim=-1), min=0.0))
    by_rijk = torch.stack([
        torch.stack([q_abs[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01], dim=-1),
        torch.stack([m21 - m12, q_abs[..., 1] ** 2, m10 + m01, m02 + m20], dim=-1),
        torch.stack([m02 - m20, m10 + m01, q_abs[..., 2] ** 2, m12 + m21], dim=-1),
        torch.stack([m10 - m01, m20 + m02, m21 + m12, q_abs[..., 3] ** 2], dim=-1)], dim=-2)
    floor = torch.full((), 0.1, dtype=q_abs.dtype, device=q_abs.device)
    candidates = by_rijk / (2.0 * q_abs[..., None].max(floor))
    idx = q_abs.argmax(dim=-1).unsqueeze(-1).unsqueeze(-1).expand(*batch, 1, 4)
    return candidates.gather(-2, idx).squeeze(-2)


def matrix_to_quaternion(R):
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions (w, x, y, z), w >= 0."""
    if not isinstance(R, Tensor):
        return _matrix_to_quaternion_np(R)
    q = _matrix_to_quaternion(R)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def _matrix_to_quaternion_np(R) -> np.ndarray:
    """(3, 3) -> (4,) w >= 0, by the trace (Shepperd's branches)."""
    R = np.asarray(R, dtype=float)
    tr = np.trace(R)
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def matrix_to_rotation_vector(R):
    """(..., 3, 3) -> (..., 3) axis x angle, the angle in [0, pi]."""
    R, was_numpy = _as_tensor(R)
    q = _matrix_to_quaternion(R)
    norms = torch.norm(q[..., 1:], p=2, dim=-1, keepdim=True)
    half = torch.atan2(norms, q[..., :1])
    angle = 2 * half
    small = 0.5 - (angle * angle) / 48             # sin(x/2)/x near 0
    ratio = torch.where(angle.abs() < 1e-6, small, torch.sin(half) / angle)
    v = q[..., 1:] / ratio
    # the shorter way round: an angle above pi is the same rotation about -axis by 2 pi - angle
    a = v.norm(dim=-1, keepdim=True)
    v = torch.where(a > torch.pi, v * (1 - 2 * torch.pi / a.clamp(min=1e-12)), v)
    return _back(v, was_numpy)


def axis_angle_to_quaternion(axis, angle: float):
    """Unit quaternion (4,) of the rotation by ``angle`` [rad] about ``axis`` (3,)."""
    axis, was_numpy = _as_tensor(axis)
    axis = axis / axis.norm()
    q = torch.cat([torch.tensor([math.cos(angle / 2)], dtype=axis.dtype), math.sin(angle / 2) * axis])
    return _back(q, was_numpy)


def axis_angle_to_matrix(axis, angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` [rad] about ``axis`` (3,) (Rodrigues), numpy."""
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def matrix_to_rpy(R) -> tuple[float, float, float]:
    """URDF roll, pitch, yaw (fixed axes x-y-z, R = Rz(y) Ry(p) Rx(r)) of (3, 3)."""
    R = np.asarray(R, dtype=float)
    p = math.atan2(-R[2, 0], math.hypot(R[0, 0], R[1, 0]))
    if abs(R[2, 0]) > 1 - 1e-9:            # gimbal lock: pitch +-90 deg, roll folded into yaw
        return 0.0, p, math.atan2(-R[0, 1], R[1, 1])
    return math.atan2(R[2, 1], R[2, 2]), p, math.atan2(R[1, 0], R[0, 0])


def slerp(q0, q1, s: float) -> np.ndarray:
    """Spherical linear interpolation from ``q0`` (4,) to ``q1`` (4,) at ``s`` in [0, 1], the
    shorter way round."""
    q0 = np.asarray(q0, dtype=float)
    q1 = np.asarray(q1, dtype=float)
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + s * (q1 - q0)
        return q / np.linalg.norm(q)
    th = math.acos(d)
    return (math.sin((1 - s) * th) * q0 + math.sin(s * th) * q1) / math.sin(th)
