"""sim.executor's start connection: from the robot's start posture into the inferred motion.

``start_connect="nullspace"`` tracks the poses from the start posture and pulls it onto the
path's own IK track in the arm's null space; the default ``"fade"`` fades the joint difference
out. Checked against pytorch-kinematics' forward kinematics of the joints (the flange stays on
the poses) and against the fade of the same start (which leaves them)."""
import numpy as np
import pytest
import torch

from sim.executor import IK_TOL_POS, START_BLEND, _fade_in, connect_track, min_jerk_profile
from sim.kinematics import forward_kinematics
from sim.robot import ARM_HOME

T = 60


class _Limits:                      # what _fade_in reads of a robot: the joint limits
    arm_lower = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
    arm_upper = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])


def _path() -> tuple[np.ndarray, np.ndarray]:
    """A smooth joint path (T, 7) from near the rest posture, and its flange poses (T, 7)."""
    a = ARM_HOME + np.array([0.3, -0.2, 0.1, 0.3, 0.0, 0.2, -0.3])
    b = ARM_HOME + np.array([-0.4, 0.3, -0.2, 0.5, 0.3, -0.3, 0.4])
    q = a + min_jerk_profile(T, T - 1)[:, None] * (b - a)
    return q, forward_kinematics(torch.as_tensor(q)).numpy()


def _fk6(q: np.ndarray) -> np.ndarray:
    """(6,) flange position and the quaternion's vector part (locally a rotation coordinate)."""
    pose = forward_kinematics(torch.as_tensor(q)).numpy()
    return np.concatenate([pose[:3], pose[4:] * np.sign(pose[3])])


def _jacobian_fd(q: np.ndarray, h: float = 1e-6) -> np.ndarray:
    f0 = _fk6(q)
    return np.stack([(_fk6(q + h * e) - f0) / h for e in np.eye(7)], axis=1)   # (6, 7)


def _other_posture(q0: np.ndarray, steps: int = 50, size: float = 0.03) -> np.ndarray:
    """Another posture of the pose of ``q0``: walked along the self-motion (the null vector of
    a finite-difference Jacobian, numpy's SVD), each step corrected back onto the pose by
    Gauss-Newton on the same Jacobian. Independent of the executor's code."""
    target, q, prev = _fk6(q0), q0.copy(), None
    for _ in range(steps):
        n = np.linalg.svd(_jacobian_fd(q))[2][-1]
        if prev is not None and n @ prev < 0:
            n = -n
        prev = n
        q = q + size * n
        for _ in range(5):
            q = q + np.linalg.lstsq(_jacobian_fd(q), target - _fk6(q), rcond=None)[0]
    pose0 = forward_kinematics(torch.as_tensor(q0)).numpy()
    np.testing.assert_allclose(forward_kinematics(torch.as_tensor(q)).numpy()[:3], pose0[:3],
                               atol=1e-6)
    return q


def _position_miss(q: np.ndarray, poses: np.ndarray) -> np.ndarray:
    return np.linalg.norm(forward_kinematics(torch.as_tensor(q)).numpy()[:, :3] - poses[:, :3],
                          axis=1)


def test_nullspace_connection_stays_on_the_poses_and_joins_the_track():
    q_ref, poses = _path()
    start = _other_posture(q_ref[0])
    assert np.abs(start - q_ref[0]).max() > 0.2          # a posture of its own, same pose
    out = connect_track(poses, start, q_ref, START_BLEND)
    assert out is not None
    q, joined = out
    n_blend = round(START_BLEND * (T - 1))
    assert n_blend <= joined < T
    np.testing.assert_allclose(q[0], start, atol=1e-9)   # from where the robot stands
    np.testing.assert_array_equal(q[joined:], q_ref[joined:])    # then the track as it is
    assert np.abs(q[joined - 1] - q_ref[joined - 1]).max() < 0.05
    assert np.abs(q[joined] - q_ref[joined]).max() == 0.0
    assert _position_miss(q, poses).max() <= IK_TOL_POS  # the flange on the poses throughout
    # the fade of the same start leaves them on the way
    faded = _fade_in(q_ref.copy(), start, START_BLEND, _Limits)
    assert _position_miss(faded, poses).max() > 5 * _position_miss(q, poses).max()
    assert _position_miss(faded, poses).max() > 0.01
    # joint steps stay small: the posture migrates, it does not jump
    assert np.abs(np.diff(q, axis=0)).max() < 0.3


def test_a_start_on_a_disconnected_branch_is_not_connected():
    """A track no self-motion of the poses reaches (joint 7 turned by 2.5 rad: another flange
    orientation at every step): the posture is pulled towards it but never within
    ``CONNECT_JOIN``, and ``connect_track`` says so (None: the executor fades) instead of
    returning joints that leave the poses."""
    q_ref, poses = _path()
    out = connect_track(poses, q_ref[0], q_ref + np.array([0, 0, 0, 0, 0, 0, 2.5]), START_BLEND)
    assert out is None


def test_the_executor_connects_or_says_it_faded(scene_dict, monkeypatch):
    """PyBullet's own arm state. The executor's IK track is made to begin on another posture
    than the robot's start (as when the forward track from the start misses a waypoint and the
    grasp branch's track is used): with ``"nullspace"`` the flange follows the poses (within
    a few millimetres at every step) where the fade leaves them, and ``extra["start_connect"]``
    tells the step it joined at; the fade is the default and says nothing."""
    pytest.importorskip("pybullet")
    import sim.executor as executor
    q_ref, poses = _path()
    start_q = _other_posture(q_ref[0])
    monkeypatch.setattr(executor, "_track", lambda poses_, seed, start=None, posture=None:
                        (q_ref.copy(), np.zeros((T, 2))))
    scene = scene_dict("hardness")
    hand = np.zeros((T, 5))
    got = {}
    for how in (None, "nullspace"):
        kw = {} if how is None else {"start_connect": how}
        res = executor.execute(scene, poses, hand, arm_kind="pose", sensor_noise="zero",
                               start=(start_q, np.zeros(5)), max_joint_speed=None, **kw)
        got[how] = res
        np.testing.assert_allclose(res.arm_joints[0], start_q, atol=0.02)
    assert "start_connect" not in got[None].extra
    assert isinstance(got["nullspace"].extra["start_connect"], int)
    miss = {k: np.linalg.norm(r.extra["pybullet_pose"][:, :3] - poses[:, :3], axis=1)
            for k, r in got.items()}
    assert miss["nullspace"].max() < 0.01
    assert miss[None].max() > 2 * miss["nullspace"].max()
    with pytest.raises(ValueError, match="start_connect"):
        executor.execute(scene, poses, hand, arm_kind="pose", start=(start_q, np.zeros(5)),
                         start_connect="teleport")


def test_bridge_in_moves_by_minimum_jerk_from_the_start_onto_the_track():
    """``bridge_in``: starts at the start posture, is the track itself from the step it reaches
    it on, and in between the start plus the minimum-jerk share 10 s^3 - 15 s^4 + 6 s^5 of the
    way to that step's track posture (closed form)."""
    from sim.executor import bridge_in
    q_ref, _ = _path()
    start = q_ref[0] + np.array([0.4, -0.3, 0.2, 0.5, -0.6, 0.3, 1.0])
    for share in (0.2, 0.5):
        q = bridge_in(q_ref, start, share)
        n = round(share * (T - 1))
        np.testing.assert_array_equal(q[0], start)
        np.testing.assert_array_equal(q[n:], q_ref[n:])
        s = np.arange(n + 1) / n
        m = 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5
        np.testing.assert_allclose(q[:n], start + m[:n, None] * (q_ref[n] - start),
                                   rtol=0, atol=1e-12)
        assert np.all(np.diff(m) >= 0)                       # monotone: no overshoot


def test_the_guard_bridges_a_faded_start_that_hits(scene_dict, monkeypatch):
    """``execute(guard=True)`` (``guard_bridges`` on, the default) with a start on another posture than the
    track (the executor's track replaced by a known one, as above) and a virtual obstacle (a
    sphere the flange must keep out of, in place of PyBullet's closest points) put where the
    fade passes: without bridges (``guard_bridges=False``) the guard cannot clear it (lifting the poses does not move the
    fade); with them the executed command is the bridge of a share of ``GUARD_BRIDGES`` that
    keeps the flange out of the sphere over the transit (forward kinematics of the command),
    the nearest to the poses among the bridges that do, and the step-0 posture is the start."""
    pytest.importorskip("pybullet")
    import sim.executor as executor
    from sim.blend import blend_from
    from sim.executor import GUARD_BRIDGES, GUARD_EVERY, bridge_in, transit_end
    q_ref, poses = _path()
    start_q = q_ref[0] + np.array([0.0, 0.5, 0.0, -0.6, 0.0, 0.4, 0.0])
    flange = lambda q: forward_kinematics(torch.as_tensor(q)).numpy()[..., :3]  # noqa: E731
    fade = _fade_in(q_ref.copy(), start_q, START_BLEND, _Limits)
    end = transit_end(poses[:, :3])
    steps = list(range(1, end, GUARD_EVERY))
    centre = flange(fade[steps[len(steps) // 3]])
    near = {s: np.linalg.norm(flange(bridge_in(q_ref, start_q, s))[steps] - centre, axis=1).min()
            for s in GUARD_BRIDGES}
    radius = 0.5 * max(near.values())
    assert radius > 0.005, near                      # some bridge keeps away from the sphere
    clear = [s for s in GUARD_BRIDGES if near[s] > radius]

    def sphere_hits(world, q_arm, hand, steps_, margin=None, static=False):
        return [int(t) for t in steps_
                if np.linalg.norm(flange(q_arm[t]) - centre) < radius]

    monkeypatch.setattr(executor, "_track", lambda poses_, seed, start=None, posture=None:
                        (q_ref.copy(), np.zeros((T, 2))))
    monkeypatch.setattr(executor, "path_hits", sphere_hits)
    # the shares tried in the reverse order: the first clear one is then not the nearest
    monkeypatch.setattr(executor, "GUARD_BRIDGES", tuple(reversed(GUARD_BRIDGES)))
    scene = scene_dict("hardness")
    hand = np.zeros((T, 5))
    run = dict(arm_kind="pose", sensor_noise="zero", start=(start_q, np.zeros(5)),
               max_joint_speed=None, guard=True)
    plain = executor.execute(scene, poses, hand, guard_bridges=False, **run)
    assert plain.extra["guard"]["n_hits"] > 0 and not plain.extra["guard"]["cleared"]
    assert "connect" not in plain.extra["guard"]
    np.testing.assert_allclose(plain.extra["arm_command"], fade, atol=1e-12)
    res = executor.execute(scene, poses, hand, **run)
    info = res.extra["guard"]
    assert info["cleared"] and info["connect"] in clear and info["lift_m"] == 0.0
    cmd = res.extra["arm_command"]
    np.testing.assert_allclose(cmd, bridge_in(q_ref, start_q, info["connect"]), atol=1e-12)
    assert np.linalg.norm(flange(cmd[1:end]) - centre, axis=1).min() >= radius
    blended = blend_from(poses.copy(), forward_kinematics(torch.as_tensor(start_q)).numpy(),
                         START_BLEND)
    off = {s: np.linalg.norm(flange(bridge_in(q_ref, start_q, s)) - blended[:, :3], axis=1).max()
           for s in clear}
    assert off[info["connect"]] == min(off.values())
    assert len(clear) > 1 and info["connect"] != max(clear)    # not merely the first that clears
    np.testing.assert_allclose(cmd[0], start_q, atol=1e-12)
    assert "_track" not in res.extra and "_track" not in plain.extra


def test_late_bridges_are_kept_out_of_the_objects_up_to_their_join(scene_dict, monkeypatch):
    """``execute(guard=True, guard_late_bridges=True)``: a bridge that joins the track after the
    transit's end (``GUARD_REACH`` shortened so that the transit ends before the 0.4 and 0.5
    bridges join) is also checked from the transit's end to its join, at
    ``LATE_BRIDGE_MARGIN``. The objects are virtual (as above): in the transit only the fade
    hits, so every bridge clears it, and without the late check the nearest to the poses is
    executed; a second virtual object put on that bridge's flange between the transit's end
    and its join (and away from every other bridge there) rejects it, and the nearest of the
    others is executed instead, its late steps clear; a bridge joining by the transit's end has
    no late steps to check."""
    pytest.importorskip("pybullet")
    import sim.executor as executor
    from sim.blend import blend_from
    from sim.executor import (GUARD_BRIDGES, GUARD_EVERY, LATE_BRIDGE_MARGIN, bridge_in,
                              bridge_join, transit_end)
    q_ref, poses = _path()
    start_q = q_ref[0] + np.array([0.0, 0.5, 0.0, -0.6, 0.0, 0.4, 0.0])
    flange = lambda q: forward_kinematics(torch.as_tensor(q)).numpy()[..., :3]  # noqa: E731
    monkeypatch.setattr(executor, "GUARD_REACH", 0.45)
    end = transit_end(poses[:, :3])
    late = [s for s in GUARD_BRIDGES if bridge_join(T, s) > end]
    assert late and len(late) < len(GUARD_BRIDGES), (end, late)
    fade = _fade_in(q_ref.copy(), start_q, START_BLEND, _Limits)
    blended = blend_from(poses.copy(), forward_kinematics(torch.as_tensor(start_q)).numpy(),
                         START_BLEND)
    bridges = {s: bridge_in(q_ref, start_q, s) for s in GUARD_BRIDGES}
    off = {s: np.linalg.norm(flange(q) - blended[:, :3], axis=1).max() for s, q in bridges.items()}
    nearest = min(off, key=off.get)
    assert nearest in late                      # the case: the nearest bridge joins late
    t_mid = (end + bridge_join(T, nearest)) // 2
    centre = flange(bridges[nearest][t_mid])
    gap = min(np.linalg.norm(flange(q[end:bridge_join(T, s)]) - centre, axis=1).min()
              for s, q in bridges.items() if s in late and s != nearest) if len(late) > 1 else 1.0
    radius = 0.5 * gap
    assert radius > 0.005
    margins = []

    def virtual_hits(world, q_arm, hand, steps_, margin=None, static=False):
        out = []
        for t in steps_:
            if t < end:          # the transit: only the fade is in an object
                if np.abs(q_arm[t] - fade[t]).max() < 1e-12 and t > 0:
                    out.append(int(t))
            else:                # after it (the late check only looks there)
                margins.append(margin)
                if np.linalg.norm(flange(q_arm[t]) - centre) < radius:
                    out.append(int(t))
        return out

    monkeypatch.setattr(executor, "_track", lambda poses_, seed, start=None, posture=None:
                        (q_ref.copy(), np.zeros((T, 2))))
    monkeypatch.setattr(executor, "path_hits", virtual_hits)
    scene = scene_dict("hardness")
    hand = np.zeros((T, 5))
    run = dict(arm_kind="pose", sensor_noise="zero", start=(start_q, np.zeros(5)),
               max_joint_speed=None, guard=True)
    plain = executor.execute(scene, poses, hand, **run)
    assert plain.extra["guard"]["connect"] == nearest and not margins
    assert "late_rejected" not in plain.extra["guard"]
    res = executor.execute(scene, poses, hand, guard_late_bridges=True, **run)
    info = res.extra["guard"]
    others = {s: o for s, o in off.items() if s != nearest}
    assert info["cleared"] and info["connect"] == min(others, key=others.get)
    assert info["late_rejected"] == 1
    cmd = res.extra["arm_command"]
    np.testing.assert_allclose(cmd, bridges[info["connect"]], atol=1e-12)
    assert np.linalg.norm(flange(cmd[end:]) - centre, axis=1).min() >= radius or \
        bridge_join(T, info["connect"]) <= end
    assert margins and set(margins) == {LATE_BRIDGE_MARGIN}
    # the late steps checked: from the transit's end to the join, every GUARD_EVERY
    seen = []
    monkeypatch.setattr(executor, "path_hits",
                        lambda world, q, hand, steps_, margin=None, static=False:
                        seen.append(list(steps_)) or [])
    assert executor.late_bridge_clear(None, bridges[nearest], hand, nearest, end)
    assert seen == [list(range(end, bridge_join(T, nearest), GUARD_EVERY))]
    early = min(GUARD_BRIDGES)
    assert bridge_join(T, early) <= end
    assert executor.late_bridge_clear(None, bridges[early], hand, early, end)
    assert seen[-1] == []
