"""The executor's transit guard (``execute(guard=True)``): a transit that passes through an
object is lifted clear before the rollout; the approach and grasp stay as inferred."""
import numpy as np
import pytest

from sim.executor import GUARD_REACH, lift_profile, transit_end


def test_lift_profile_rises_holds_and_falls_back():
    T, first, last, end = 120, 30, 50, 90
    f = lift_profile(T, first, last, end, ramp=10)
    assert f[0] == 0.0 and (f[end:] == 0.0).all()
    assert np.allclose(f[first:last + 1], 1.0)
    assert (f >= 0).all() and (f <= 1).all()
    assert (np.diff(f[:first + 1]) >= 0).all() and (np.diff(f[last:end + 1]) <= 0).all()
    # a hit right after the start still ramps over at least `ramp` steps
    g = lift_profile(T, 2, 20, 60, ramp=10)
    assert g[2] < 0.5 and g[10] == 1.0 and g[0] == 0.0


def test_transit_end_is_where_the_flange_stays_near_the_grasp():
    x = np.zeros((100, 3))
    x[:, 0] = np.linspace(1.0, 0.0, 100)        # 1 m straight to the grasp at 0
    end = transit_end(x)
    d = np.linalg.norm(x - x[-1], axis=1)
    assert d[end - 1] > GUARD_REACH and (d[end:] <= GUARD_REACH).all()
    assert transit_end(np.zeros((5, 3))) == 0


pytest.importorskip("pybullet")


@pytest.fixture(scope="module")
def world(scene_world):
    with scene_world("multi_object") as w:
        yield w


@pytest.mark.slow               # ~9 s: the guard is opt-in
def test_a_transit_through_another_object_is_lifted_clear(world, first_demo):
    """A demo's own motion bent so that mid-transit the palm passes through another object:
    without the guard that object is pushed; with it the guard finds the hits, lifts the
    transit, and the executed arm keeps clear of the object (PyBullet's own closest points on
    the executed joints and the object's recorded pose); the grasp end is the same."""
    from sim.executor import execute, path_hits
    from sim.kinematics import forward_kinematics
    import torch
    demo = first_demo(world, 0, tries=8)                      # a bottle grasp
    a = demo.arrays
    pose = np.asarray(a["arm_pose"], dtype=float).copy()
    other = "mug"
    assert other != world.scene.interactions[0].object
    obj = np.asarray(world.p.getBasePositionAndOrientation(world.objects[other].body)[0])
    end = transit_end(pose[:, :3])
    mid = end // 2
    bend = lift_profile(len(pose), mid - 3, mid + 3, end, ramp=max(4, mid // 2))
    pose[:, :3] += bend[:, None] * (obj + np.array([0, 0, 0.12]) - pose[mid, :3])
    run = dict(arm_kind="pose", sensor_noise="zero", world=world, seed=0,
               target=world.scene.interactions[0].object)
    hand = np.asarray(a["hand"], dtype=float)
    plain = execute(world.scene, pose, hand, **run)
    assert other in plain.extra["object_moved"]                # the bent transit pushes it
    guarded = execute(world.scene, pose, hand, guard=True, **run)
    info = guarded.extra["guard"]
    assert info["n_hits"] > 0 and info["cleared"] and info["lift_m"] > 0
    assert other not in guarded.extra["object_moved"]
    # the executed joints keep clear of the objects over the transit (margin 0: no contact)
    assert not path_hits(world, guarded.arm_joints, guarded.hand, range(1, end), margin=0.0)
    # the grasp end is the motion's own: the last executed flange positions agree
    p_plain = forward_kinematics(torch.as_tensor(plain.arm_joints[-1])).numpy()[:3]
    p_guard = forward_kinematics(torch.as_tensor(guarded.arm_joints[-1])).numpy()[:3]
    assert np.linalg.norm(p_guard - pose[-1, :3]) < 0.02
    assert guarded.extra["ik_error"].shape == (len(pose), 2)


def _on_polyline(path: np.ndarray, place: float, point: np.ndarray) -> bool:
    i = min(int(np.floor(place)), len(path) - 2)
    return np.allclose(path[i] + (place - i) * (path[i + 1] - path[i]), point, atol=1e-12)


def test_retime_keeps_the_path_and_the_speed_limit():
    """A path with a jump: the retimed one moves at most max_speed * dt per step on every
    joint, visits the same polyline in order (hand at the same place), never runs ahead of the
    motion's own timing, and ends where the motion ends; a path within the limit is unchanged."""
    from sim.executor import retime
    rng = np.random.default_rng(0)
    T, dt, vmax = 60, 1 / 60, 3.0
    q = np.cumsum(rng.normal(0, 0.01, (T, 7)), axis=0)
    q[20:] += np.array([1.5, -0.8, 0, 0, 0.4, 0, 0])            # 90 rad/s in one step
    hand = np.linspace(0, 1, T)[:, None] * np.ones(5)
    q2, h2, place = retime(q, hand, vmax, dt)
    assert len(q2) > T and len(q2) == len(h2) == len(place)
    assert (np.abs(np.diff(q2, axis=0)) <= vmax * dt + 1e-12).all()
    steps = np.diff(place)
    assert (steps > 0).all() and (steps <= 1 + 1e-12).all()
    assert place[0] == 0 and place[-1] == T - 1
    assert np.array_equal(q2[-1], q[-1]) and np.array_equal(h2[-1], hand[-1])
    assert all(_on_polyline(q, s, x) for s, x in zip(place, q2))
    assert all(_on_polyline(hand, s, x) for s, x in zip(place, h2))
    # the jump takes at least its largest joint change / (vmax dt) steps
    assert len(q2) - T >= int(1.5 / (vmax * dt)) - 2
    slow = np.cumsum(np.full((T, 7), 0.01), axis=0)
    q3, h3, p3 = retime(slow, hand, vmax, dt)
    assert q3 is slow and h3 is hand and np.array_equal(p3, np.arange(T))
    with pytest.raises(ValueError, match="max_joint_speed"):
        retime(q, hand, 0.0, dt)


def test_execute_with_a_joint_speed_limit(world, first_demo):
    """A limit above the motion's own speed changes nothing (bit for bit); a limit below it
    slows the motion: more executed steps, the result read back at the motion's steps (its
    last row the execution's last step)."""
    from sim.executor import execute
    demo = first_demo(world, 0, tries=8)
    q = np.asarray(demo.arrays["arm_joints"], dtype=float)
    hand = np.asarray(demo.arrays["hand"], dtype=float)
    # each execution in a world of its own (a reused world keeps PyBullet's contact caches)
    run = dict(arm_kind="joints", sensor_noise="zero", seed=0)
    plain = execute(world.scene, q, hand, **run)
    fast = np.abs(np.diff(q, axis=0)).max() * 60
    same = execute(world.scene, q, hand, max_joint_speed=2 * fast, **run)
    assert same.extra["retimed"]["executed_steps"] == len(q)
    for a, b in ((plain.tactile, same.tactile), (plain.arm_joints, same.arm_joints),
                 (plain.hand, same.hand)):
        assert np.array_equal(a, b)
    slow = execute(world.scene, q, hand, max_joint_speed=fast / 3, **run)
    info = slow.extra["retimed"]
    assert info["executed_steps"] > len(q) + 10
    assert slow.tactile.shape == plain.tactile.shape and slow.arm_joints.shape == (len(q), 7)
    step_of = np.array(info["step_of"])
    assert step_of[0] == 0 and step_of[-1] == info["executed_steps"] - 1
    assert (np.diff(step_of) >= 1).all()
    assert len(slow.extra["arm_command"]) == info["executed_steps"]
    assert (np.abs(np.diff(slow.extra["arm_command"], axis=0)) * 60 <= fast / 3 + 1e-9).all()


def test_the_static_check_flags_a_robot_in_the_table_and_nothing_else(world):
    """``path_hits(static=True)``: a configuration whose hand is pushed into the table is
    flagged (PyBullet's own contact detection says it penetrates the table), one clear of
    everything is not, and without ``static`` the table is not looked at (as before)."""
    from sim.executor import path_hits
    from sim.robot import ARM_HOME
    from sim.kinematics import forward_kinematics
    import torch
    p, r = world.p, world.robot
    table = world.extra["table"]
    clear = np.asarray(ARM_HOME, dtype=float)
    # bend the shoulder and elbow down until PyBullet puts the robot into the table
    low = None
    for k in np.linspace(0.0, 1.5, 31):
        q = clear.copy()
        q[1] += k
        q[3] = min(q[3] + k, -0.07)
        r.reset(q, np.zeros(5))
        p.performCollisionDetection()
        if any(c[8] < -0.005 for c in p.getClosestPoints(r.body, table, 0.0)):
            low = q
            break
    assert low is not None, "no bend of the arm reached the table"
    assert forward_kinematics(torch.as_tensor(low)).numpy()[2] < \
        forward_kinematics(torch.as_tensor(clear)).numpy()[2]
    q = np.stack([clear, low])
    hand = np.zeros((2, 5))
    r.reset(clear, np.zeros(5))
    assert not any(p.getClosestPoints(r.body, b, 0.015) for b in
                   [o.body for o in world.objects.values()] + list(world.extra["static"]))
    r.reset(low, np.zeros(5))
    low_near_object = any(p.getClosestPoints(r.body, o.body, 0.015)
                          for o in world.objects.values())
    assert path_hits(world, q, hand, range(2), static=True) == [1]
    assert path_hits(world, q, hand, range(2)) == ([1] if low_near_object else [])
    world.reset()
