"""The executor's grasp guard (``execute(guard_grasp=True)``): the arm's own links kept out of
the objects over the approach and grasp by turning the motion about the grasped object's
vertical axis (as the demonstrator varies the approach's yaw about the object)."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sim.executor import GUARD_RAMP, turn_about


def _poses(T: int = 50, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    p = np.cumsum(rng.normal(0, 0.01, (T, 3)), axis=0) + [0.5, 0.1, 0.3]
    q = Rotation.from_rotvec(np.cumsum(rng.normal(0, 0.02, (T, 3)), axis=0) + [2.0, 0.3, 0.1])
    xyzw = q.as_quat()
    return np.concatenate([p, xyzw[:, [3, 0, 1, 2]]], axis=1)


def test_turn_about_is_a_rigid_turn_about_the_vertical_axis_after_the_transit():
    """From ``end`` on every pose is turned by the whole angle about the vertical axis through
    the pivot (scipy's rotations as the reference): positions keep their height and distance
    to the axis, orientations are Rz(angle) R; step 0 is untouched; in between the turn grows
    monotonically."""
    poses, pivot, angle, end = _poses(), np.array([0.6, -0.05]), np.radians(8.0), 30
    out = turn_about(poses, pivot, angle, end)
    Rz = Rotation.from_rotvec([0.0, 0.0, angle])
    rel = poses[end:, :3] - [*pivot, 0.0]
    np.testing.assert_allclose(out[end:, :3], Rz.apply(rel) + [*pivot, 0.0], atol=1e-12)
    want = (Rz * Rotation.from_quat(poses[end:, [4, 5, 6, 3]])).as_quat()[:, [3, 0, 1, 2]]
    want *= np.sign((want * poses[end:, 3:]).sum(1, keepdims=True))
    np.testing.assert_allclose(out[end:, 3:], want, atol=1e-12)
    np.testing.assert_array_equal(out[0], poses[0])
    np.testing.assert_allclose(out[:, 2], poses[:, 2], atol=1e-15)
    # the turn of each step, read back from the positions about the axis
    a0 = np.arctan2(*(poses[:, [1, 0]] - pivot[[1, 0]]).T)
    a1 = np.arctan2(*(out[:, [1, 0]] - pivot[[1, 0]]).T)
    turned = np.angle(np.exp(1j * (a1 - a0)))
    assert (np.diff(turned[:end + 1]) >= -1e-12).all() and np.isclose(turned[end], angle)
    # a quaternion keeps its sign (no flip against the input: the executor's poses stay continuous)
    assert ((out[:, 3:] * poses[:, 3:]).sum(1) > 0).all()
    # a transit shorter than the ramp still turns over GUARD_RAMP steps
    short = turn_about(poses, pivot, angle, 2)
    assert not np.allclose(short[2, :3], out[end, :3]) and np.allclose(
        short[GUARD_RAMP:, :3], Rz.apply(poses[GUARD_RAMP:, :3] - [*pivot, 0]) + [*pivot, 0])


def test_turn_about_by_zero_changes_nothing():
    poses = _poses()
    np.testing.assert_allclose(turn_about(poses, np.array([0.3, 0.2]), 0.0, 20), poses,
                               atol=1e-15)


pytest.importorskip("pybullet")


@pytest.fixture(scope="module")
def world(scene_world):
    with scene_world("multi_object") as w:
        yield w


def _move(world, name: str, xyz) -> None:
    p, body = world.p, world.objects[name].body
    p.resetBasePositionAndOrientation(body, list(xyz), p.getBasePositionAndOrientation(body)[1])


def test_arm_hits_sees_the_arm_not_the_hand_and_grasped_object_the_hand(world, first_demo):
    """At a demo's grasp posture: ``grasped_object`` names the demo's object (its own hand is
    around it); ``arm_hits`` ignores the hand's contact with it, and flags an object put where
    the forearm (``panda_link5``, PyBullet's own link state) is, which ``path_hits`` (every
    robot link) flags too. Objects put back after."""
    from sim.executor import arm_hits, grasped_object, path_hits
    demo = first_demo(world, 0, tries=8)               # a bottle grasp
    q = np.asarray(demo.arrays["arm_joints"][-1:], dtype=float)
    hand = np.asarray(demo.arrays["hand"][-1:], dtype=float)
    target = world.scene.interactions[0].object
    p, r = world.p, world.robot
    state = p.saveState()
    try:
        assert grasped_object(world, q[0], hand[0]) == target
        assert path_hits(world, q, hand, range(1), margin=0.01) == [0]     # the hand is on it
        assert arm_hits(world, q, hand, range(1), margin=0.0) == []
        names = [p.getJointInfo(r.body, j)[12].decode() for j in range(p.getNumJoints(r.body))]
        r.reset(q[0], hand[0])
        forearm = np.asarray(p.getLinkState(r.body, names.index("panda_link5"))[4])
        other = next(n for n in world.objects if n != target)
        _move(world, other, forearm - [0.0, 0.0, 0.05])
        assert arm_hits(world, q, hand, range(1), margin=0.0) == [0]
        _move(world, other, forearm + [0.0, 0.0, 3.0])                   # far above: clear
        assert arm_hits(world, q, hand, range(1), margin=0.01) == []
    finally:
        p.restoreState(state)
        p.removeState(state)


def test_posture_branches_one_per_branch_the_medoid_first():
    """Three tight clusters of postures far apart (more than the tolerance on some joint): one
    representative each, the first the medoid of all (the least summed Chebyshev distance,
    scipy's cdist), then the others by how many postures they hold, every posture within the
    tolerance of a representative, ``most`` keeping the first rows; one cluster: the medoid
    alone."""
    from scipy.spatial.distance import cdist
    from tacpromp_app.evaluation import posture_branches
    rng = np.random.default_rng(3)
    centres = np.array([[0.0] * 7, [1.6, -1.2, 1.5, 0, 0, 0, 0], [-1.7, 0.5, -1.4, 0, 0, 0, 0]])
    q = np.concatenate([c + rng.uniform(-0.1, 0.1, (n, 7)) for c, n in zip(centres, (9, 6, 3))])
    reps = posture_branches(q, tol=0.8)
    assert reps.shape == (3, 7)
    np.testing.assert_array_equal(reps[0], q[np.argmin(cdist(q, q, "chebyshev").sum(1))])
    own = [int(np.argmin(np.abs(centres - r).max(1))) for r in reps]
    assert sorted(own) == [0, 1, 2]
    assert (cdist(q, reps, "chebyshev").min(1) <= 0.8).all()
    assert own == [0, 1, 2]                         # the medoid's, then by population
    np.testing.assert_array_equal(posture_branches(q, tol=0.8, most=2), reps[:2])
    one = posture_branches(q[:9], tol=0.8)
    np.testing.assert_array_equal(one, q[:9][[np.argmin(cdist(q[:9], q[:9], "chebyshev").sum(1))]])


def test_execute_rejects_a_posture_of_the_wrong_shape():
    from sim.executor import execute
    arm, hand = np.zeros((5, 7)), np.zeros((5, 5))
    for bad in (np.zeros(6), np.zeros((2, 6)), np.zeros((0, 7)), np.full(7, np.nan)):
        with pytest.raises(ValueError, match="posture wants 7 finite arm joints"):
            execute({}, arm, hand, posture=bad)


def test_the_grasp_guard_tries_the_other_postures_then_the_turns(scene_dict, monkeypatch):
    """The guard's choice among its candidates, with the executor's IK replaced by known tracks
    and the objects by a virtual one (as tests/sim/test_start_connect.py does): the IK's track
    ends on joint 0 = the posture asked for plus the poses' turn (read back from their final
    yaw); the virtual object holds every arm whose final joint 0 is within 0.3 rad of 0.
    Posture 0 (joint 0 = 0) hits; of the alternatives (0.2: still in it; 0.9: clear) the first
    that clears is executed; where no alternative is given, the first turn of
    ``GRASP_TURNS_DEG`` that clears (joint 0 moves 0.04 rad a degree: +-6 deg do not, 12 does); where nothing clears, the motion
    as inferred. Without ``guard_grasp`` nothing of this runs."""
    pytest.importorskip("pybullet")
    import torch
    import sim.executor as executor
    from sim.kinematics import forward_kinematics
    from scipy.spatial.transform import Rotation as R
    T = 40
    q_ref = np.tile(np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]), (T, 1))
    q_ref[:, 1] += np.linspace(0.0, 0.4, T)
    poses = forward_kinematics(torch.as_tensor(q_ref)).numpy()
    yaw0 = R.from_quat(poses[-1, [4, 5, 6, 3]]).as_euler("ZYX")[0]

    def track(poses_, seed, start=None, posture=None, **kw):
        turn = R.from_quat(poses_[-1, [4, 5, 6, 3]]).as_euler("ZYX")[0] - yaw0
        q = q_ref.copy()
        q[:, 0] += (0.0 if posture is None else posture[0]) + np.degrees(turn) * 0.04
        return q, np.zeros((T, 2))

    def virtual_hits(world, q_arm, hand, steps, margin=None):
        return [int(t) for t in steps if abs(q_arm[t, 0]) < 0.3]

    monkeypatch.setattr(executor, "_track", track)
    monkeypatch.setattr(executor, "_grasp_solution",
                        lambda pose, posture, seed: track(np.tile(pose, (T, 1)), seed,
                                                          posture=posture)[0][-1])
    monkeypatch.setattr(executor, "arm_hits", virtual_hits)
    monkeypatch.setattr(executor, "path_hits", lambda *a, **k: [])
    monkeypatch.setattr(executor, "grasped_object", lambda world, q, hand: "toy")
    scene = scene_dict("hardness")
    hand = np.zeros((T, 5))
    run = dict(arm_kind="pose", sensor_noise="zero", max_joint_speed=None, guard=True)
    p0 = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785])
    alt = [p0 + [0.2, 0, 0, 0, 0, 0, 0], p0 + [0.9, 0, 0, 0, 0, 0, 0]]
    plain = executor.execute(scene, poses, hand, posture=np.stack([p0, *alt]), **run)
    assert "n_arm_hits" not in plain.extra["guard"]
    assert np.abs(plain.extra["arm_command"][-1, 0]) < 1e-9
    res = executor.execute(scene, poses, hand, posture=np.stack([p0, *alt]),
                           guard_grasp=True, **run)
    info = res.extra["guard"]
    assert info["n_arm_hits"] > 0 and info["arm_cleared"]
    assert info["posture"] == 2 and info["turn_deg"] == 0.0 and info["pivot"] == "toy"
    np.testing.assert_allclose(res.extra["arm_command"][1:, 0], 0.9, atol=1e-9)
    turned = executor.execute(scene, poses, hand, posture=p0, guard_grasp=True, **run)
    info = turned.extra["guard"]
    assert info["arm_cleared"] and info["posture"] == 0
    assert info["turn_deg"] == 12.0 == next(d for d in executor.GRASP_TURNS_DEG
                                           if abs(d) * 0.04 >= 0.3)
    assert abs(turned.extra["arm_command"][-1, 0]) >= 0.3
    monkeypatch.setattr(executor, "GRASP_TURNS_DEG", (1.0, -1.0))
    stuck = executor.execute(scene, poses, hand, posture=p0, guard_grasp=True, **run)
    assert not stuck.extra["guard"]["arm_cleared"] and stuck.extra["guard"]["turn_deg"] == 0.0
    assert np.abs(stuck.extra["arm_command"][-1, 0]) < 1e-9
