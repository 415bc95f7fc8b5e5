"""The simulated hardness scene: robot, fingertip sensors, demonstrations, execution."""
import numpy as np
import pytest
import torch

pytest.importorskip("pybullet")
pytest.importorskip("pytorch_kinematics")

from sim.demonstrator import demonstrate
from sim.executor import IK_TOL_POS, IK_TOL_ROT, execute
from sim.kinematics import forward_kinematics
from sim.scenes import World
from sim.tactile import TactileSensors


@pytest.fixture(scope="module")
def world(scene_world):
    with scene_world("hardness") as w:
        yield w


@pytest.fixture(scope="module")
def demos(world, first_demo):
    return [first_demo(world, label) for label in range(3)]


def _final_force(demo, finger):
    return np.linalg.norm(demo.arrays["tactile"][-1].reshape(5, 3)[finger]) / 1000.0  # N


def test_sensors_read_zero_in_free_air(world):
    from sim.robot import ARM_PARK
    world.reset(ARM_PARK, np.zeros(5))
    s = TactileSensors(world.robot, "zero")
    for _ in range(50):
        world.p.stepSimulation()
        s.accumulate()
    assert np.abs(s.read()).max() < 20.0          # mN


def test_demo_arrays_have_the_dataset_shapes(demos):
    for d in demos:
        T = len(d)
        assert d.arrays["tactile"].shape == (T, 15)
        assert d.arrays["hand"].shape == (T, 5)
        assert d.arrays["arm_pose"].shape == (T, 7)
        assert d.arrays["arm_joints"].shape == (T, 7)
        assert d.arrays["time"].shape == (T,)
        assert 140 <= T <= 250
        q = d.arrays["arm_pose"][:, 3:]
        assert np.allclose(np.linalg.norm(q, axis=1), 1.0)
        assert ((q[1:] * q[:-1]).sum(1) > 0).all()      # sign-continuous


def test_fk_of_recorded_joints_matches_recorded_pose(demos):
    for d in demos:
        fk = forward_kinematics(torch.as_tensor(d.arrays["arm_joints"])).numpy()
        rec = d.arrays["arm_pose"]
        assert np.abs(fk[:, :3] - rec[:, :3]).max() < 1e-3          # < 1 mm
        assert np.allclose(np.linalg.norm(rec[:, 3:], axis=1), 1.0, atol=1e-12)
        # rotation angle between the two, robust near zero: 2 asin(|vector part of q_fk^-1 q|)
        w1, v1, w2, v2 = fk[:, 3], fk[:, 4:], rec[:, 3], rec[:, 4:]
        vec = w1[:, None] * v2 - w2[:, None] * v1 - np.cross(v1, v2)
        assert (2 * np.arcsin(np.linalg.norm(vec, axis=1).clip(max=1.0))).max() < 1e-3


def test_ring_and_little_read_zero_in_the_three_finger_grasp(demos):
    top = demos[2]
    assert _final_force(top, 3) < 0.05 and _final_force(top, 4) < 0.05
    for finger in (0, 1, 2):
        assert _final_force(top, finger) > 0.15


def test_hard_part_gives_larger_forces_than_soft_part(demos):
    hard = np.mean([_final_force(d, f) for d in demos[:2] for f in range(5)])
    soft = np.mean([_final_force(demos[2], f) for f in range(3)])
    assert hard > 1.5 * soft, (hard, soft)


def test_same_seed_gives_identical_demos(world, demos):
    """Bit-identical in a fresh world; after other demos in the same client, identical up to
    the physics engine's float round-off (restoreState keeps no solver warm start)."""
    fresh = World.build(world.scene)
    try:
        a, _, _ = demonstrate(fresh, demos[0].label, demos[0].seed, "default")
    finally:
        fresh.close()
    fresh = World.build(world.scene)
    try:
        b, _, _ = demonstrate(fresh, demos[0].label, demos[0].seed, "default")
    finally:
        fresh.close()
    for k, v in a.arrays.items():
        np.testing.assert_array_equal(v, b.arrays[k])
    again, _, _ = demonstrate(world, demos[2].label, demos[2].seed, "zero")
    for k, v in demos[2].arrays.items():
        np.testing.assert_allclose(v, again.arrays[k], rtol=1e-5, atol=1e-3)


@pytest.mark.parametrize("arm_kind", ["joints", "pose"])
def test_executing_a_demo_reproduces_its_final_tactile_response(world, demos, arm_kind):
    """Joints: the whole demo; pose: from the pre-grasp on (the last 100 steps), through IK."""
    errs = []
    for d in demos:
        start = 0 if arm_kind == "joints" else len(d) - 100
        arm = d.arrays["arm_joints" if arm_kind == "joints" else "arm_pose"][start:]
        r = execute(world.scene, arm, d.arrays["hand"][start:], arm_kind=arm_kind,
                    sensor_noise="zero", world=world)
        assert r.grasped, r.failure
        assert r.tactile.shape == (len(d) - start, 15)
        if arm_kind == "pose":   # the demo's own poses are reachable: every waypoint met
            assert r.extra["ik_error"].shape == (len(d) - start, 2)
            assert (r.extra["ik_error"] <= [IK_TOL_POS, IK_TOL_ROT]).all()
        err = np.linalg.norm((r.tactile[-1] - d.arrays["tactile"][-1]).reshape(5, 3), axis=1)
        errs.append(err.mean() / 1000.0)
        fk_err = np.abs(r.arm_pose[:, :3] - d.arrays["arm_pose"][start:, :3]).max()
        assert fk_err < 0.02
    print(f"{arm_kind}: final tactile error, mean over fingertips [N]:", np.round(errs, 3))
    # N; hard grasps press 15-20 N per fingertip. Replaying the joints is close; through IK
    # the arm may take another branch and one finger may settle differently (friction).
    if arm_kind == "joints":
        assert max(errs) < 1.0
    else:
        assert np.median(errs) < 1.0 and max(errs) < 4.0


def test_unreachable_pose_is_a_failure_or_a_value_error(world, demos):
    arm = demos[1].arrays["arm_pose"][-100:].copy()
    arm[-30:, 0] += 1.5                       # the last 30 poses out of reach
    hand = demos[1].arrays["hand"][-100:]
    r = execute(world.scene, arm, hand, world=world, sensor_noise="zero")
    assert not r.grasped and r.failure == "unreachable pose at step 70"
    assert (r.extra["ik_error"][:70] <= [IK_TOL_POS, IK_TOL_ROT]).all()
    assert (r.extra["ik_error"][70:, 0] > 1.0).all()
    # the arm is held at the last reachable waypoint: it comes to rest there
    assert len(r.arm_joints) == 100
    assert np.abs(np.diff(r.arm_joints[85:], axis=0)).max() < 1e-3
    with pytest.raises(ValueError, match="unreachable"):
        execute(world.scene, arm, hand, world=world, strict=True)


def test_a_stretch_out_of_reach_on_the_way_is_bridged_in_joint_space(world, demos):
    d = demos[1]
    arm = d.arrays["arm_pose"][-100:].copy()
    arm[20:30, 0] += 1.5                      # ten poses of the approach out of reach
    r = execute(world.scene, arm, d.arrays["hand"][-100:], world=world, sensor_noise="zero")
    assert r.extra["bridged"] == [(20, 30)]
    assert (r.extra["ik_error"][20:30, 0] > 1.0).all()
    assert (np.delete(r.extra["ik_error"], np.s_[20:30], axis=0) <= [IK_TOL_POS, IK_TOL_ROT]).all()
    assert r.grasped, r.failure             # the rest of the demo's own path still grasps
    # the executed flange leaves the bridged poses alone: it stays within the arm's reach
    assert np.abs(r.arm_pose[20:30, 0] - arm[20:30, 0]).min() > 1.0


@pytest.mark.slow
def test_inverse_dynamics_controller_tracks_a_demo(world, demos):
    d = demos[0]
    r = execute(world.scene, d.arrays["arm_joints"], d.arrays["hand"], arm_kind="joints",
                sensor_noise="zero", controller="inverse_dynamics", world=world)
    err = np.abs(r.arm_pose[:, :3] - d.arrays["arm_pose"][:, :3]).max()
    print(f"inverse dynamics: max flange position error {err * 1000:.1f} mm, {r.failure}")
    assert err < 0.02


def test_client_binds_each_function_once_with_its_own_client_id(world):
    """sim.scenes.Client keeps the bound function: the same client id as BulletClient's, one
    object per name (not a new partial per call), and ``disconnect`` is never kept."""
    import pybullet as pb
    p = world.p
    step = p.getNumBodies
    assert p.getNumBodies is step                    # kept on the instance
    assert step.keywords == {"physicsClientId": p._client}
    assert step() == pb.getNumBodies(physicsClientId=p._client)
    p.disconnect                                     # looked up, not called
    assert "disconnect" not in vars(p)


def test_finger_targets_follow_the_coupling_file_and_pybullet_limits(world):
    """Robot.finger_targets (its coupling and limits read once) against the figures file and
    PyBullet's joint info read now, for commands inside and beyond the actuator ranges."""
    from sim.robot import ACTUATORS, actuator_coupling, actuator_ranges
    r = world.robot
    lo, hi = actuator_ranges().T
    rng = np.random.default_rng(3)
    for cmd in [lo, hi, hi + 0.5, lo - 0.5, rng.uniform(lo, hi)]:
        got = r.finger_targets(cmd)
        want = {}
        for a, c in zip(ACTUATORS, np.clip(cmd, lo, hi)):
            for name, mult in actuator_coupling()[a].items():
                j = r.finger_joints[name]
                info = world.p.getJointInfo(r.body, j)
                want[j] = min(max(mult * c, info[8]), info[9])
        assert got.keys() == want.keys()
        np.testing.assert_array_equal(list(got.values()), [want[j] for j in got])
