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
