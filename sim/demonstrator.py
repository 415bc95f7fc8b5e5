"""Scripted demonstrations, in place of the paper's glove teleoperation.

One demonstration of interaction ``label`` with seed ``seed`` (everything random is drawn from
``numpy.random.default_rng(seed)``):

1. the grasp: the interaction's nominal palm pose on its object part, moved along the part's
   axis (``along``), sideways (``shift``) and along the palm normal (``depth``), turned about the
   object axis (``yaw``) and tilted (``tilt``); the final hand command is drawn in the
   interaction's ``close`` ranges. Where the grasp lands changes what the fingertips feel (the
   hard part is a frustum: its radius, hence the finger closure and the contact directions,
   changes along it; the soft part is a spring whose force grows with the squeeze);
2. the initial pose, drawn in the paper's Appendix C ranges (``initial_pose``), redrawn while
   the IK cannot reach it or the robot would start in contact with the scene;
3. the motion: a Cartesian transit to a pre-grasp pose ``standoff`` behind the grasp along the
   palm normal (minimum-jerk timing, a random sideways bump of up to ``path_bump``, orientation
   by slerp, the hand pre-shaping on the way), a straight approach, closing the hand
   (minimum-jerk), holding. Phase lengths are drawn in ``timing``.

The Cartesian path goes through the waypoint IK :func:`sim.kinematics.inverse_kinematics` on
PyBullet's kinematics of the world's robot and is played by :func:`sim.executor.rollout`; what
is recorded is the robot's actual state.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from tacpromp_torch.data import Demonstration
from tacpromp_torch.orientation import (axis_angle_to_matrix, make_continuous,
                                        matrix_to_quaternion, slerp)

from .config import InteractionConfig, SceneConfig
from .executor import check_grasp, rollout
from .kinematics import PyBulletArm, inverse_kinematics
from .robot import ACTUATORS, ARM_HOME, actuator_ranges, mount_transform
from .scenes import World
from .tactile import TactileSensors, noise_free_reading


MAX_DRAWS = 60          # initial poses drawn before a plan is given up


class PlanningError(RuntimeError):
    """No reachable initial pose / path was found for a demonstration."""


@dataclass
class Plan:
    arm_q: np.ndarray           # (T, 7) joint targets
    hand: np.ndarray            # (T, 5) actuator commands
    grasp_pose: np.ndarray      # (7,) flange pose at the grasp, wxyz
    expected: list[int]         # fingers that must touch
    unexpected: list[int]       # fingers that must not
    variation: dict             # the drawn grasp variation (for the record's info)
    resampled_initial: int = 0


def min_jerk(n: int) -> np.ndarray:
    """(n,) the minimum-jerk profile 10 s^3 - 15 s^4 + 6 s^5 on s in (0, 1]."""
    s = np.arange(1, n + 1) / n
    return 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5


def _u(rng, lo_hi) -> float:
    lo, hi = (float(x) for x in lo_hi)
    return float(rng.uniform(lo, hi)) if hi > lo else lo


def nominal_palm_rotation(inter: InteractionConfig) -> np.ndarray:
    x = np.asarray(inter.palm_x, dtype=float)
    z = np.asarray(inter.palm_z, dtype=float)
    x /= np.linalg.norm(x)
    z = z - np.dot(z, x) * x
    z /= np.linalg.norm(z)
    return np.stack([x, np.cross(z, x), z], axis=1)


def flange_from_palm(p_palm, R_palm) -> tuple[np.ndarray, np.ndarray]:
    xyz_m, R_m = mount_transform()
    R_f = R_palm @ R_m.T
    return p_palm - R_f @ xyz_m, R_f


def pose7(p, R) -> np.ndarray:
    return np.concatenate([p, matrix_to_quaternion(R)])


def grasp_pose(world: World, inter: InteractionConfig, rng
               ) -> tuple[np.ndarray, np.ndarray, dict]:
    """(flange grasp pose (7,), flange pre-grasp pose (7,), drawn variation)."""
    var = {"along": _u(rng, inter.along),
           "shift": _u(rng, inter.shift),
           "depth": _u(rng, inter.depth),
           "yaw": math.radians(inter.yaw) * rng.uniform(-1, 1),
           "tilt": math.radians(inter.tilt) * rng.uniform(-1, 1),
           "tilt_axis": rng.uniform(0, 2 * math.pi),
           "standoff": _u(rng, inter.standoff)}
    point, R_obj = world.part_frame(inter.object, inter.part, var["along"])
    R0 = R_obj @ nominal_palm_rotation(inter)
    a = var["tilt_axis"]
    tilt_axis = R0 @ np.array([0.0, math.cos(a), math.sin(a)])      # in the palm plane
    R = axis_angle_to_matrix(R_obj[:, 2], var["yaw"]) @ axis_angle_to_matrix(tilt_axis,
                                                                              var["tilt"]) @ R0
    g = np.asarray(inter.grasp_centre, dtype=float) + np.array([var["depth"], var["shift"], 0])
    p_palm = point - R @ g
    pf, Rf = flange_from_palm(p_palm, R)
    pre = pf + var["standoff"] * R[:, 0]          # back along the palm normal
    return pose7(pf, Rf), pose7(pre, Rf), var


def nominal_grasp_quaternion(world: World, inter: InteractionConfig) -> np.ndarray:
    point, R_obj = world.part_frame(inter.object, inter.part)
    _, Rf = flange_from_palm(point, R_obj @ nominal_palm_rotation(inter))
    return matrix_to_quaternion(Rf)


def sample_initial_pose(scene: SceneConfig, rng) -> np.ndarray:
    """(7,) flange pose drawn in the ``initial_pose`` ranges (paper Appendix C), wxyz."""
    c = scene.initial_pose
    p = [_u(rng, getattr(c, k)) for k in ("x", "y", "z")]
    q = np.array([_u(rng, getattr(c, k)) for k in ("qw", "qx", "qy", "qz")])
    while np.linalg.norm(q) < 1e-3:
        q = np.array([_u(rng, getattr(c, k)) for k in ("qw", "qx", "qy", "qz")])
    return np.concatenate([p, q / np.linalg.norm(q)])


def _ik(world: World, poses, q0, restarts: int = 0, seed: int = 0) -> np.ndarray:
    """Joints (T, 7) reaching flange poses (T, 7) [position, wxyz] on PyBullet's kinematics of
    the world's robot (moves its arm); ``restarts`` random starts, tried in turn after ``q0``
    for the first pose. Raises ``ValueError("unreachable pose at step t ...")``."""
    q = inverse_kinematics(torch.as_tensor(np.atleast_2d(poses)), torch.as_tensor(q0),
                           kinematics=PyBulletArm(world.robot), tol_pos=1e-3, tol_rot=2e-2,
                           first_iters=120, restarts=restarts, seed=seed, pick="first")
    return q.numpy()


def _in_contact(world: World, margin: float = 0.01) -> bool:
    r = world.robot
    others = list(world.extra["static"]) + [o.body for o in world.objects.values()]
    return any(world.p.getClosestPoints(r.body, b, margin) for b in others)


def _path_hits(world: World, q, margin: float = 0.015) -> bool:
    r = world.robot
    for j, v in zip(r.arm, q):
        world.p.resetJointState(r.body, j, float(v))
    return any(world.p.getClosestPoints(r.body, o.body, margin) for o in world.objects.values()) \
        or any(world.p.getClosestPoints(r.body, b, 0.0) for b in world.extra["static"])


def _nominal_pre_grasp_joints(world: World, label: int) -> np.ndarray:
    """Joint angles of the interaction's pre-grasp without variation (an IK warm start that
    does not depend on the demo), computed once per world."""
    cache = world.extra.setdefault("nominal_pre_grasp", {})
    if label not in cache:
        inter = world.scene.interactions[label]
        point, R_obj = world.part_frame(inter.object, inter.part)
        R = R_obj @ nominal_palm_rotation(inter)
        pf, Rf = flange_from_palm(point - R @ np.asarray(inter.grasp_centre, dtype=float), R)
        pre = pose7(pf + float(np.mean(inter.standoff)) * R[:, 0], Rf)
        # among IK solutions from many starts, the collision-free one nearest the rest posture
        rng = np.random.default_rng(label)
        r = world.robot
        r.reset(ARM_HOME, np.zeros(5))      # the same hand for the collision checks, always
        starts = [ARM_HOME] + [ARM_HOME + rng.normal(size=7) * 0.6 for _ in range(15)] + \
            [rng.uniform(r.arm_lower, r.arm_upper) for _ in range(24)]
        best, best_cost = ARM_HOME, np.inf
        for q0 in starts:
            try:
                q = _ik(world, pre, q0)[0]
            except ValueError:
                continue
            cost = float(np.sum((q - ARM_HOME) ** 2)) + (100.0 if _path_hits(world, q) else 0.0)
            if cost < best_cost:
                best, best_cost = q, cost
        cache[label] = best
    return cache[label]


def plan_demo(world: World, label: int, rng) -> Plan:
    cfg = world.scene
    inter = cfg.interactions[label]
    grasp, pre, var = grasp_pose(world, inter, rng)
    tm = cfg.timing
    n_transit, n_approach, n_close, n_hold = (int(rng.integers(r[0], r[1] + 1))
                                              for r in (tm.transit, tm.approach, tm.close, tm.hold))
    # hand: relaxed start -> pre-shape during transit -> close pattern
    ranges = actuator_ranges()
    h0 = ranges[:, 0] + rng.uniform(*cfg.initial_pose.hand, size=5) * (ranges[:, 1] - ranges[:, 0])
    h0 = np.clip(h0, 0.0, None)
    pre_shape = np.asarray(inter.preshape, dtype=float)
    close = np.array([_u(rng, getattr(inter.close, a)) for a in ACTUATORS])
    expected = [0] + [k for k, a in zip((1, 2), ACTUATORS[2:4])
                      if getattr(inter.close, a)[1] > 0]
    ring = inter.close.ring_little_flexion[1] > 0
    expected += [3, 4] if ring else []
    unexpected = [] if ring else [3, 4]

    # approach path (pre-grasp -> grasp), straight, fixed orientation
    s = min_jerk(n_approach)
    approach = np.array([np.concatenate([pre[:3] + si * (grasp[:3] - pre[:3]), grasp[3:]])
                         for si in s])
    # IK of the pre-grasp + approach, seeded by a few postures, then a reachable initial pose
    q_pre = _ik(world, pre, _nominal_pre_grasp_joints(world, label), restarts=16,
                seed=int(rng.integers(1 << 30)))[0]
    q_approach = _ik(world, approach, q_pre)
    bump_max = cfg.path_bump
    for attempt in range(MAX_DRAWS):
        init = sample_initial_pose(cfg, rng)
        try:
            q_init = _ik(world, init, q_pre, restarts=2, seed=int(rng.integers(1 << 30)))[0]
        except ValueError:
            continue
        world.robot.reset(q_init, h0)
        if _in_contact(world):
            continue
        bump_dir = rng.normal(size=3)
        bump = bump_max * rng.uniform(0, 1) * bump_dir / np.linalg.norm(bump_dir)
        bump[2] += cfg.path_lift * (0.5 + attempt / MAX_DRAWS)
        s = min_jerk(n_transit)
        turn = cfg.turn_share
        s_rot = min_jerk(max(1, int(round(turn * n_transit))))
        s_rot = np.concatenate([s_rot, np.ones(n_transit - len(s_rot))])
        transit = np.array([np.concatenate([init[:3] + si * (pre[:3] - init[:3])
                                            + math.sin(math.pi * si) * bump,
                                            slerp(init[3:], pre[3:], ri)])
                            for si, ri in zip(s, s_rot)])
        try:
            q_transit = _ik(world, transit, q_init)
        except ValueError:
            # the straight Cartesian transit leaves the reachable set: move in joint space
            # (minimum jerk from q_init to q_pre, bent by a random joint offset)
            dq = rng.normal(size=7) * cfg.joint_bump
            q_transit = np.array([q_init + si * (q_pre - q_init) + math.sin(math.pi * si) * dq
                                  for si in s])
            q_transit = np.clip(q_transit, world.robot.arm_lower + 0.01, world.robot.arm_upper - 0.01)
        # a teleoperator steers clear of the scene on the way: redraw a colliding transit
        if any(_path_hits(world, q) for q in q_transit[::3]):
            continue
        # the approach goes on from where the transit ended: the arm is redundant, and a
        # transit that reaches the pre-grasp pose in another posture than q_pre (by up to
        # 0.3 rad seen) would make the arm jump there within one recorded step
        q_approach = _ik(world, approach, q_transit[-1])
        break
    else:
        raise PlanningError(f"no reachable initial pose in {MAX_DRAWS} draws")
    arm_q = np.concatenate([q_init[None], q_transit, q_approach,
                            np.repeat(q_approach[-1:], n_close + n_hold, 0)])
    hand = [h0]
    hand += [h0 + si * (pre_shape - h0) for si in min_jerk(n_transit)]
    hand += [pre_shape] * n_approach
    hand += [pre_shape + si * (close - pre_shape) for si in min_jerk(n_close)]
    hand += [close] * n_hold
    var.update(close=close.tolist(), phases=[n_transit, n_approach, n_close, n_hold],
               initial_pose=init.tolist(), attempts=attempt + 1)
    return Plan(arm_q, np.array(hand), grasp, expected, unexpected, var, attempt)


def demonstrate(world: World, label: int, seed: int, sensor_noise="default"
                ) -> tuple[Demonstration | None, str | None, dict]:
    """Plan and record one demonstration. Returns (demo or None, failure or None, variation)."""
    rng = np.random.default_rng(seed)
    world.reset()
    try:
        plan = plan_demo(world, label, rng)
    except (PlanningError, ValueError) as e:
        return None, f"planning failed: {e}", {}
    world.reset(plan.arm_q[0], plan.hand[0])
    sensors = TactileSensors(world.robot, sensor_noise, np.random.default_rng([seed, 1]))
    rec = rollout(world, plan.arm_q, plan.hand, sensors)
    failure = check_grasp(world, noise_free_reading(world.robot), plan.expected, plan.unexpected)
    failure = failure or sensors.failure()       # a reading that was not touch (sim.tactile)
    ref = nominal_grasp_quaternion(world, world.scene.interactions[label])
    rec["arm_pose"][:, 3:] = make_continuous(rec["arm_pose"][:, 3:], ref)
    if failure is not None:
        return None, failure, plan.variation
    demo = Demonstration(arrays=rec, label=int(label), seed=int(seed))
    return demo, None, plan.variation


# the IK warm start of an interaction's pre-grasp, computed once per world (sim.record fills it
# from the nominal scene when the objects are moved)
nominal_pre_grasp_joints = _nominal_pre_grasp_joints
