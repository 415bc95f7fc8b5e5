"""Franka Panda kinematics with pytorch-kinematics: batched forward kinematics and waypoint IK.

The pose is the flange frame (``panda_link8``, where the hand is mounted and what a dataset's
``arm_pose`` records): position [m] then unit quaternion in (w, x, y, z) order. The chain is read
offline from pybullet_data's ``franka_panda/panda.urdf`` (the arm joints of the project's
generated robot URDF are the same), with the robot base at the world origin.
"""
from __future__ import annotations

import contextlib
import io
import logging
from functools import lru_cache

import torch

from tacpromp_torch.orientation import (make_continuous, matrix_to_quaternion,
                                        matrix_to_rotation_vector, quaternion_to_matrix)

from .robot import FLANGE_LINK, panda_urdf_path

N_JOINTS = 7


@lru_cache(maxsize=8)
def _chain(urdf: str, dtype: torch.dtype, device: str):
    import pytorch_kinematics as pk
    logging.getLogger("pytorch_kinematics").setLevel(logging.ERROR)
    with open(urdf, "rb") as f:
        data = f.read()
    # the URDF parser prints a line for every tag it does not know; silence it
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        chain = pk.build_serial_chain_from_urdf(data, FLANGE_LINK)
    return chain.to(dtype=dtype, device=device)


def panda_chain(dtype: torch.dtype = torch.float64, device: str | torch.device = "cpu",
                urdf: str | None = None):
    """The Panda serial chain base -> flange (a pytorch_kinematics SerialChain)."""
    return _chain(urdf or str(panda_urdf_path()), dtype, str(device))


def joint_limits(dtype: torch.dtype = torch.float64, device="cpu") -> torch.Tensor:
    """(7, 2) lower and upper joint limits [rad]."""
    lo, hi = panda_chain(dtype, device).get_joint_limits()
    return torch.stack([torch.as_tensor(lo, dtype=dtype, device=device),
                        torch.as_tensor(hi, dtype=dtype, device=device)], dim=-1)


def forward_kinematics(joints: torch.Tensor, continuous: bool = True) -> torch.Tensor:
    """Flange pose of joint angles, (..., T, 7) or (7,) -> (..., T, 7) [position, (w, x, y, z)].

    Batched over every leading axis. With ``continuous`` the quaternion sign is made continuous
    along the time axis (the second to last one; the first sample has w >= 0).
    """
    joints = torch.as_tensor(joints)
    if not joints.is_floating_point():
        joints = joints.to(torch.float64)
    shape = joints.shape[:-1]
    chain = panda_chain(joints.dtype, joints.device)
    m = chain.forward_kinematics(joints.reshape(-1, N_JOINTS)).get_matrix()
    pose = torch.cat([m[:, :3, 3], matrix_to_quaternion(m[:, :3, :3])], dim=-1).reshape(*shape, 7)
    if continuous and len(shape) >= 1:
        pose = torch.cat([pose[..., :3], make_continuous(pose[..., 3:])], dim=-1)
    return pose


def _pose_error(m: torch.Tensor, target_p: torch.Tensor, target_R: torch.Tensor) -> torch.Tensor:
    """(B, 6) [position error, rotation error as axis * angle] in the base frame."""
    e_p = target_p - m[:, :3, 3]
    e_r = matrix_to_rotation_vector(target_R @ m[:, :3, :3].transpose(-1, -2))
    return torch.cat([e_p, e_r], dim=-1)


def _dls(chain, q: torch.Tensor, target_p, target_R, limits, iters: int, damping: float,
         tol_p: float, tol_r: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Damped least-squares (pseudo-inverse) IK iterations on a batch (B, 7); clamps to limits."""
    lo, hi = limits[:, 0], limits[:, 1]
    eye = torch.eye(6, dtype=q.dtype, device=q.device)
    for _ in range(iters):
        m = chain.forward_kinematics(q).get_matrix()
        err = _pose_error(m, target_p, target_R)
        done = (err[:, :3].norm(dim=-1) < tol_p) & (err[:, 3:].norm(dim=-1) < tol_r)
        if bool(done.all()):
            break
        J = chain.jacobian(q)                                   # (B, 6, 7), base frame
        JJt = J @ J.transpose(-1, -2) + (damping ** 2) * eye
        dq = (J.transpose(-1, -2) @ torch.linalg.solve(JJt, err.unsqueeze(-1))).squeeze(-1)
        step = dq.abs().max(dim=-1, keepdim=True).values.clamp(min=0.5) / 0.5
        q = torch.where(done.unsqueeze(-1), q, torch.minimum(torch.maximum(q + dq / step, lo), hi))
    m = chain.forward_kinematics(q).get_matrix()
    return q, _pose_error(m, target_p, target_R)


def _split_pose(poses: torch.Tensor):
    return poses[..., :3], quaternion_to_matrix(poses[..., 3:7])


def inverse_kinematics(poses: torch.Tensor, q_init: torch.Tensor, *, tol_pos: float = 1e-3,
                       tol_rot: float = 1e-2, iters: int = 30, damping: float = 0.02,
                       margin: float = 0.01, restarts: int = 0, seed: int = 0,
                       restart_scale: float | None = None,
                       prefer: torch.Tensor | None = None, retries: int = 0,
                       on_miss: str = "raise", return_error: bool = False):
    """Joint angles that reach flange ``poses`` (T, 7) [position, wxyz], waypoint by waypoint.

    Pseudo-inverse (damped least-squares) IK on the pytorch-kinematics Jacobian: waypoint t is
    warm-started from the solution of waypoint t-1 (the first from ``q_init`` (7,)), every
    iterate is clamped to the joint limits (shrunk by ``margin``), so solutions respect them.
    ``restarts`` > 0 adds random starts for the first waypoint: uniform in the joint limits, or
    ``q_init`` + N(0, ``restart_scale``^2). The most accurate is kept, or with ``prefer`` (7,)
    the solution nearest to it among those within tolerance (this picks the IK branch).

    A waypoint whose error stays above ``tol_pos`` [m] / ``tol_rot`` [rad] (the warm start is
    stuck, typically on a joint limit) is retried from ``retries`` starts around the warm start
    (N(0, 0.3^2) rad per joint); of those within tolerance the one nearest the warm start is
    kept, so the path stays on its branch (with the first waypoint's solution as one more
    start; a run of misses is retried at every fifth waypoint only). If it is still missed:
    ``on_miss="raise"`` raises ``ValueError("unreachable pose at step t ...")``;
    ``on_miss="nearest"`` keeps the closest solution and goes on (best-effort tracking, as a
    Cartesian controller does);
    ``on_miss="stop"`` ends the track there: the joints stay at the last waypoint reached and
    the errors of the missed waypoint and all after it are ``inf``.

    Returns (T, 7) in the dtype of ``poses``; with ``return_error`` also (T, 2): each waypoint's
    position [m] and rotation [rad] error.
    """
    if on_miss not in ("raise", "nearest", "stop"):
        raise ValueError(f"on_miss must be 'raise', 'nearest' or 'stop', not {on_miss!r}")
    poses = torch.as_tensor(poses)
    if not poses.is_floating_point():
        poses = poses.to(torch.float64)
    squeeze = poses.ndim == 1
    poses = poses.reshape(-1, 7)
    dtype, device = poses.dtype, poses.device
    chain = panda_chain(dtype, device)
    lim = joint_limits(dtype, device)
    lim = torch.stack([lim[:, 0] + margin, lim[:, 1] - margin], dim=-1)
    q = torch.as_tensor(q_init, dtype=dtype, device=device).reshape(1, 7)
    q = torch.minimum(torch.maximum(q, lim[:, 0]), lim[:, 1])
    tp, tR = _split_pose(poses)
    out = torch.empty(len(poses), 7, dtype=dtype, device=device)
    errors = torch.empty(len(poses), 2, dtype=dtype, device=device)
    g_retry = torch.Generator().manual_seed(seed + 1)
    stuck = 0                   # waypoints missed in a row
    q_first = q                 # the first waypoint's solution, once there is one
    for t in range(len(poses)):
        starts = q
        n_iter = iters
        if t == 0:
            n_iter = max(iters, 100)
            if restarts > 0:
                g = torch.Generator().manual_seed(seed)
                if restart_scale is None:
                    r = torch.rand(restarts, 7, generator=g, dtype=dtype).to(device)
                    extra = lim[:, 0] + r * (lim[:, 1] - lim[:, 0])
                else:
                    r = torch.randn(restarts, 7, generator=g, dtype=dtype).to(device)
                    extra = torch.minimum(torch.maximum(q + restart_scale * r, lim[:, 0]), lim[:, 1])
                starts = torch.cat([q, extra], dim=0)
        B = len(starts)
        qs, err = _dls(chain, starts, tp[t].expand(B, 3), tR[t].expand(B, 3, 3), lim, n_iter,
                       damping, tol_pos * 0.05, tol_rot * 0.05)
        score = err[:, :3].norm(dim=-1) + 0.1 * err[:, 3:].norm(dim=-1)
        if t == 0 and prefer is not None:
            ok = (err[:, :3].norm(dim=-1) <= tol_pos) & (err[:, 3:].norm(dim=-1) <= tol_rot)
            if bool(ok.any()):
                pref = torch.as_tensor(prefer, dtype=dtype, device=device).reshape(1, 7)
                score = torch.where(ok, (qs - pref).norm(dim=-1), torch.full_like(score, 1e9))
        k = int(score.argmin())
        e_p, e_r = float(err[k, :3].norm()), float(err[k, 3:].norm())
        missed = e_p > tol_pos or e_r > tol_rot
        if missed and retries > 0 and stuck % 5 == 0:
            r = torch.randn(retries, 7, generator=g_retry, dtype=dtype).to(device)
            extra = torch.minimum(torch.maximum(q + 0.3 * r, lim[:, 0]), lim[:, 1])
            extra = torch.cat([extra, q_first], dim=0)
            qr, er = _dls(chain, extra, tp[t].expand(retries + 1, 3),
                          tR[t].expand(retries + 1, 3, 3),
                          lim, max(iters, 100), damping, tol_pos * 0.05, tol_rot * 0.05)
            ok = (er[:, :3].norm(dim=-1) <= tol_pos) & (er[:, 3:].norm(dim=-1) <= tol_rot)
            if bool(ok.any()):
                far = torch.full((retries + 1,), 1e9, dtype=dtype, device=device)
                dist = torch.where(ok, (qr - q).norm(dim=-1), far)
                j = int(dist.argmin())
                qs, err, k = qr, er, j
                e_p, e_r = float(err[k, :3].norm()), float(err[k, 3:].norm())
        missed = e_p > tol_pos or e_r > tol_rot
        # a run of missed waypoints is one obstruction (the path is smooth): retried at every
        # fifth waypoint only
        stuck = stuck + 1 if missed else 0
        if missed and on_miss == "stop":
            out[t:] = q[0]
            errors[t:] = float("inf")
            break
        if missed and on_miss == "raise":
            raise ValueError(f"unreachable pose at step {t}: position {poses[t, :3].tolist()}, "
                             f"IK error {e_p * 1000:.1f} mm / {e_r:.3f} rad (joint limits respected)")
        q = qs[k:k + 1]
        if t == 0:
            q_first = q
        out[t] = q[0]
        errors[t, 0], errors[t, 1] = e_p, e_r
    if squeeze:
        out, errors = out[0], errors[0]
    return (out, errors) if return_error else out
