"""How a motion is connected to where the robot stands: the start's offset fading out by minimum
jerk (the executor's blend, :func:`sim.executor.execute` with ``start``). NumPy and torch only,
no PyBullet: ``tacpromp_app.evaluation.blend_start`` scores a prediction the same way without a
world."""
from __future__ import annotations

import numpy as np
import torch

# a robot started where it stands (``start``) blends into the motion over this share of it
# (the demonstrations' transit from their random start ends at phase 0.3-0.5) ...
START_BLEND = 0.4


def blend_from(poses: np.ndarray, start: np.ndarray, share: float) -> np.ndarray:
    """Poses (T, 7) [position, wxyz] moved so that they begin at ``start`` (7,): the offset
    from ``start`` to the first pose (a translation, and a rotation about one axis) applied
    in full at step 0 and fading out by minimum jerk to none after ``share`` of the steps."""
    from tacpromp_torch.orientation import (axis_angle_to_matrix, make_continuous,
                                            matrix_to_quaternion, matrix_to_rotation_vector,
                                            quaternion_to_matrix)
    T = len(poses)
    fade = start_fade(T, share)
    R = quaternion_to_matrix(torch.as_tensor(poses[:, 3:], dtype=torch.float64)).numpy()
    R0 = quaternion_to_matrix(torch.as_tensor(start[3:], dtype=torch.float64)).numpy()
    rv = matrix_to_rotation_vector(torch.as_tensor(R0 @ R[0].T)).numpy()
    angle = float(np.linalg.norm(rv))
    axis = rv / angle if angle > 1e-12 else np.array([0.0, 0.0, 1.0])
    out = poses.copy()
    out[:, :3] += fade[:, None] * (start[:3] - poses[0, :3])
    Rb = np.stack([axis_angle_to_matrix(axis, f * angle) @ Rt for f, Rt in zip(fade, R)])
    q = make_continuous(matrix_to_quaternion(torch.as_tensor(Rb)).numpy())
    if np.dot(q[-1], poses[-1, 3:]) < 0:         # the same hemisphere as the given poses
        q = -q
    out[:, 3:] = q
    return out


def min_jerk(s: np.ndarray) -> np.ndarray:
    """The minimum-jerk profile of the phase ``s`` in [0, 1]."""
    return 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5


def min_jerk_profile(T: int, n: int) -> np.ndarray:
    """(T,) 0 at step 0 rising by minimum jerk to 1 at step ``n`` (and after)."""
    return min_jerk(np.clip(np.arange(T) / max(int(n), 1), 0.0, 1.0))


def start_fade(T: int, share: float) -> np.ndarray:
    """(T,) 1 at step 0 falling by minimum jerk to 0 after ``share`` of the steps: how much of
    the difference to the robot's start is left at each step."""
    return 1.0 - min_jerk_profile(T, max(1, round(share * (T - 1))))
