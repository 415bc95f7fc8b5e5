"""Franka Panda kinematics: batched forward kinematics and the one waypoint IK.

The pose is the flange frame (``panda_link8``, where the hand is mounted and what a dataset's
``arm_pose`` records): position [m] then unit quaternion in (w, x, y, z) order, with the robot
base at the world origin.

:func:`inverse_kinematics` runs on a kinematics backend (:class:`Kinematics`), anything with

- ``limits``: (7, 2) lower and upper joint limits [rad],
- ``pose(q)``: (B, 7) joint angles -> flange position (B, 3) and rotation matrix (B, 3, 3),
- ``jacobian(q)``: (B, 7) -> (B, 6, 7) [linear; angular] flange Jacobian in the base frame,
- ``pose_error(q, target_p, target_R)``: (B, 6) [target position - position, rotation vector
  (axis * angle) of target_R R^T], in the base frame,

all torch tensors. Two backends: :class:`PandaChain`, the pytorch-kinematics chain read offline
from pybullet_data's ``franka_panda/panda.urdf`` (batched, needs no world; the executor's and
:func:`forward_kinematics`' kinematics), and :class:`PyBulletArm`, PyBullet's own model of a
robot loaded in a world (C++, one configuration at a time; the demonstrator's). The arm joints of
the project's generated robot URDF are those of ``panda.urdf``, so both are the same kinematics,
to PyBullet's float32 link states (< 1e-7 m).
"""
from __future__ import annotations

import contextlib
import io
import logging
import math
from functools import lru_cache
from typing import Protocol

import numpy as np
import torch
from torch import Tensor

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


class Kinematics(Protocol):
    """A kinematics backend of :func:`inverse_kinematics` (see the module docstring)."""

    limits: Tensor

    def pose(self, q: Tensor) -> tuple[Tensor, Tensor]: ...

    def jacobian(self, q: Tensor) -> Tensor: ...

    def pose_error(self, q: Tensor, target_p: Tensor, target_R: Tensor) -> Tensor: ...


class PandaChain:
    """The pytorch-kinematics chain as a backend: batched, in ``dtype`` on ``device``.

    The link transforms of the last configuration asked for are kept, so that the pose and the
    Jacobian of one configuration (an IK iteration asks for both) share one forward pass: the
    same numbers as two passes."""

    def __init__(self, dtype: torch.dtype = torch.float64, device: str | torch.device = "cpu"):
        self.chain = panda_chain(dtype, device)
        self.limits = joint_limits(dtype, device)
        self._eef = self.chain._serial_eef_frame_idx
        self._last = None           # (q, all link transforms) of the last configuration

    def _transforms(self, q: Tensor) -> Tensor:
        last = self._last
        if last is not None and last[0].shape == q.shape and torch.equal(last[0], q):
            return last[1]
        transforms = self.chain.forward_kinematics_tensor(q)
        self._last = (q.clone(), transforms)
        return transforms

    def pose(self, q: Tensor) -> tuple[Tensor, Tensor]:
        m = self._transforms(q)[self._eef]
        return m[:, :3, 3], m[:, :3, :3]

    def jacobian(self, q: Tensor) -> Tensor:
        return self.chain.jacobian_tensor(q, all_transforms=self._transforms(q))

    def pose_error(self, q: Tensor, target_p: Tensor, target_R: Tensor) -> Tensor:
        p, R = self.pose(q)
        e_r = matrix_to_rotation_vector(target_R @ R.transpose(-1, -2))
        return torch.cat([target_p - p, e_r], dim=-1)


class PyBulletArm:
    """PyBullet's kinematics of a loaded :class:`sim.robot.Robot` as a backend (float64 tensors).

    ``pose`` and ``pose_error`` set the arm joints of the robot's body to each configuration in
    turn (at rest) and read the flange's link state, so they move the robot: the arm is left at
    the last configuration asked for; the fingers are not touched. ``jacobian`` is PyBullet's
    calculateJacobian at the flange origin (finger joints at 0; they do not move the flange).
    ``pose_error`` is computed in numpy: on one configuration at a time torch's per-operation
    cost would exceed PyBullet's. The flange pose of the last configuration is kept: asked for
    again (the next waypoint's first iteration starts where the last one ended), the arm is set
    there but its link state is not read a second time.
    """

    def __init__(self, robot):
        self.p, self.body, self.arm, self.flange = robot.p, robot.body, robot.arm, robot.flange
        self.limits = torch.stack([torch.as_tensor(robot.arm_lower, dtype=torch.float64),
                                   torch.as_tensor(robot.arm_upper, dtype=torch.float64)], dim=-1)
        self._fingers = [0.0] * len(robot.finger_joints)
        self._zeros = [0.0] * (len(self.arm) + len(self._fingers))
        self._last = None           # (joints, (position, rotation)) of the last configuration

    def _flange(self, q: Tensor):
        """(position (3,), rotation (3, 3)) numpy arrays of each configuration in turn."""
        p, body = self.p, self.body
        for row in q.tolist():
            p.resetJointStatesMultiDof(body, self.arm, [[v] for v in row])
            if self._last is not None and self._last[0] == row:
                yield self._last[1]
                continue
            s = p.getLinkState(body, self.flange, computeForwardKinematics=True)
            out = np.array(s[4]), np.array(p.getMatrixFromQuaternion(s[5])).reshape(3, 3)
            self._last = (row, out)
            yield out

    def pose(self, q: Tensor) -> tuple[Tensor, Tensor]:
        pos, rot = zip(*self._flange(q))
        return (torch.as_tensor(np.array(pos), dtype=q.dtype),
                torch.as_tensor(np.array(rot), dtype=q.dtype))

    def jacobian(self, q: Tensor) -> Tensor:
        n = len(self.arm)
        out = []
        for row in q.tolist():
            lin, ang = self.p.calculateJacobian(self.body, self.flange, [0.0, 0.0, 0.0],
                                                row + self._fingers, self._zeros, self._zeros)
            out.append(np.array([lin, ang]).reshape(6, -1)[:, :n])
        return torch.as_tensor(np.array(out), dtype=q.dtype)

    def pose_error(self, q: Tensor, target_p: Tensor, target_R: Tensor) -> Tensor:
        tp, tR = target_p.numpy(), target_R.numpy()
        out = np.empty((len(q), 6))
        for b, (pos, R) in enumerate(self._flange(q)):
            out[b, :3] = tp[b] - pos
            out[b, 3:] = _rotation_vector(tR[b] @ R.T)
        return torch.as_tensor(out, dtype=q.dtype)


def _rotation_vector(R: np.ndarray) -> np.ndarray:
    """(3,) axis * angle of a rotation matrix (3, 3), numpy: :func:`matrix_to_rotation_vector`'s
    quaternion route, the angle in [0, pi]."""
    w, *v = matrix_to_quaternion(R)
    s = math.hypot(*v)
    return np.array(v) * (2 * math.atan2(s, w) / s if s > 1e-12 else 2.0)


@torch.inference_mode()     # not differentiated; spares autograd's bookkeeping on tiny tensors
def dls(kin: Kinematics, q: Tensor, target_p, target_R, limits, iters: int, damping: float,
        tol_p: float, tol_r: float) -> tuple[Tensor, Tensor]:
    """Damped least-squares (pseudo-inverse) IK iterations on a batch (B, 7): a start stops
    where its error is below ``tol_p`` / ``tol_r``; every step is scaled to move no joint by more
    than 0.5 rad and the iterate clamped to ``limits``. Returns the joints and their errors."""
    lo, hi = limits[:, 0], limits[:, 1]
    eye = torch.eye(6, dtype=q.dtype, device=q.device)
    for _ in range(iters):
        err = kin.pose_error(q, target_p, target_R)
        done = (err[:, :3].norm(dim=-1) < tol_p) & (err[:, 3:].norm(dim=-1) < tol_r)
        if bool(done.all()):
            return q, err                   # the errors of these very joints
        J = kin.jacobian(q)                                     # (B, 6, 7), base frame
        JJt = J @ J.transpose(-1, -2) + (damping ** 2) * eye
        dq = (J.transpose(-1, -2) @ torch.linalg.solve(JJt, err.unsqueeze(-1))).squeeze(-1)
        step = dq.abs().max(dim=-1, keepdim=True).values.clamp(min=0.5) / 0.5
        q = torch.where(done.unsqueeze(-1), q, torch.minimum(torch.maximum(q + dq / step, lo), hi))
    return q, kin.pose_error(q, target_p, target_R)


def _within(err: Tensor, tol_pos: float, tol_rot: float) -> Tensor:
    return (err[:, :3].norm(dim=-1) <= tol_pos) & (err[:, 3:].norm(dim=-1) <= tol_rot)


def _split_pose(poses: Tensor):
    return poses[..., :3], quaternion_to_matrix(poses[..., 3:7])


def inverse_kinematics(poses: Tensor, q_init: Tensor, *, kinematics: Kinematics | None = None,
                       tol_pos: float = 1e-3, tol_rot: float = 1e-2, iters: int = 30,
                       first_iters: int = 100, damping: float = 0.02, margin: float = 0.01,
                       restarts: int = 0, seed: int = 0, restart_scale: float | None = None,
                       prefer: Tensor | None = None, pick: str = "best", retries: int = 0,
                       on_miss: str = "raise", return_error: bool = False):
    """Joint angles that reach flange ``poses`` (T, 7) [position, wxyz], waypoint by waypoint.

    Damped least-squares (pseudo-inverse) IK on the Jacobian of ``kinematics`` (a backend, see
    the module docstring; default :class:`PandaChain` in the dtype of ``poses``): waypoint t is
    warm-started from the solution of waypoint t-1 (the first from ``q_init`` (7,)) and iterated
    up to ``iters`` times (the first waypoint ``max(iters, first_iters)``) until its error is
    below 0.05 x the tolerance; every step moves no joint by more than 0.5 rad and every iterate
    is clamped to the joint limits (shrunk by ``margin``), so solutions respect them.

    ``restarts`` > 0 adds random starts for the first waypoint, after ``q_init``: uniform in the
    joint limits, or ``q_init`` + N(0, ``restart_scale``^2). ``pick`` says which start's
    solution is kept: "best", the most accurate, or with ``prefer`` (7,) the one nearest to it
    among those within tolerance (this picks the IK branch); "first", the first start in order
    that reaches the tolerance (the starts are solved in turn until one does), else as "best".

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
    if pick not in ("best", "first"):
        raise ValueError(f"pick must be 'best' or 'first', not {pick!r}")
    poses = torch.as_tensor(poses)
    if not poses.is_floating_point():
        poses = poses.to(torch.float64)
    squeeze = poses.ndim == 1
    poses = poses.reshape(-1, 7)
    dtype, device = poses.dtype, poses.device
    kin = PandaChain(dtype, device) if kinematics is None else kinematics
    lim = kin.limits.to(dtype=dtype, device=device)
    lim = torch.stack([lim[:, 0] + margin, lim[:, 1] - margin], dim=-1)
    q = torch.as_tensor(q_init, dtype=dtype, device=device).reshape(1, 7)
    q = torch.minimum(torch.maximum(q, lim[:, 0]), lim[:, 1])
    tp, tR = _split_pose(poses)
    out = torch.empty(len(poses), 7, dtype=dtype, device=device)
    errors = torch.empty(len(poses), 2, dtype=dtype, device=device)
    g_retry = torch.Generator().manual_seed(seed + 1)
    stuck = 0                   # waypoints missed in a row
    q_first = q                 # the first waypoint's solution, once there is one

    def solve(starts: Tensor, t: int, n_iter: int) -> tuple[Tensor, Tensor]:
        B = len(starts)
        return dls(kin, starts, tp[t].expand(B, 3), tR[t].expand(B, 3, 3), lim, n_iter,
                    damping, tol_pos * 0.05, tol_rot * 0.05)

    for t in range(len(poses)):
        starts = q
        n_iter = iters
        if t == 0:
            n_iter = max(iters, first_iters)
            if restarts > 0:
                g = torch.Generator().manual_seed(seed)
                if restart_scale is None:
                    r = torch.rand(restarts, 7, generator=g, dtype=dtype).to(device)
                    extra = lim[:, 0] + r * (lim[:, 1] - lim[:, 0])
                else:
                    r = torch.randn(restarts, 7, generator=g, dtype=dtype).to(device)
                    extra = torch.minimum(torch.maximum(q + restart_scale * r, lim[:, 0]), lim[:, 1])
                starts = torch.cat([q, extra], dim=0)
        k = None
        if pick == "first" and len(starts) > 1:
            # the starts in turn, until one reaches the pose
            tried = []
            for start in starts.split(1):
                tried.append(solve(start, t, n_iter))
                if bool(_within(tried[-1][1], tol_pos, tol_rot)[0]):
                    k = len(tried) - 1
                    break
            qs, err = (torch.cat(x) for x in zip(*tried))
        else:
            qs, err = solve(starts, t, n_iter)
        if k is None:
            score = err[:, :3].norm(dim=-1) + 0.1 * err[:, 3:].norm(dim=-1)
            if t == 0 and prefer is not None:
                ok = _within(err, tol_pos, tol_rot)
                if bool(ok.any()):
                    pref = torch.as_tensor(prefer, dtype=dtype, device=device).reshape(1, 7)
                    score = torch.where(ok, (qs - pref).norm(dim=-1), torch.full_like(score, 1e9))
            k = int(score.argmin())
        e_p, e_r = float(err[k, :3].norm()), float(err[k, 3:].norm())
        missed = e_p > tol_pos or e_r > tol_rot
        if missed and retries > 0 and stuck % 5 == 0:
            r = torch.randn(retries, 7, generator=g_retry, dtype=dtype).to(device)
            extra = torch.minimum(torch.maximum(q + 0.3 * r, lim[:, 0]), lim[:, 1])
            qr, er = solve(torch.cat([extra, q_first], dim=0), t, max(iters, first_iters))
            ok = _within(er, tol_pos, tol_rot)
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
