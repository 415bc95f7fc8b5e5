"""The touch-driven final closure (``execute(controller="touch")``, :class:`sim.executor.TouchClosure`):
its schedule on a hand-made command profile, and in PyBullet against the world's own state."""
import numpy as np
import pytest

from sim.executor import TouchClosure


class _Hand:
    """Stands in for a Robot: records what the closure commands."""

    def __init__(self):
        self.calls = []

    def command_hand(self, cmd, effort_scale=None):
        self.calls.append((np.array(cmd), None if effort_scale is None else np.array(effort_scale)))


def _profile(T=60, t0=20, t1=30, top=1.0):
    """Index: 0 up to t0, a straight rise to ``top`` at t1, held; the thumb the same to half of
    it; thumb abduction constant; middle, ring+little: no closure."""
    hand = np.zeros((T, 5))
    rise = np.clip((np.arange(T) - t0) / (t1 - t0), 0.0, 1.0) * top
    hand[:, 0], hand[:, 2] = rise / 2, rise
    hand[:, 1] = 0.7
    return hand


def _target(thumb=5.0, index=5.0, middle=5.0, ring=0.0, little=0.0):
    """(15,) mN, each fingertip's force along its own x axis [N]."""
    t = np.zeros(15)
    t[0::3] = np.array([thumb, index, middle, ring, little]) * 1000.0
    return t


def _reading(**force_N):
    return _target(**{k: force_N.get(k, 0.0) for k in ("thumb", "index", "middle", "ring",
                                                        "little")})


def test_closure_follows_the_command_then_closes_on_past_its_end_until_touch():
    hand = _profile()
    c = TouchClosure(hand, _target(), min_force=0.15)
    # middle has a set point but its command does not rise: it follows the command, as do
    # thumb abduction and ring+little (anticipated without contact)
    assert c.held_at.tolist() == [-1, -2, -1, -2, -2]
    assert c.start[[0, 2]].tolist() == [20, 20] and c.end[[0, 2]].tolist() == [30, 30]
    assert c.set_point[0] == pytest.approx(5.0) and np.isnan(c.set_point[3])
    robot = _Hand()
    for t in range(len(hand)):
        c.command(t, robot)
        c.observe(t, _reading())          # nothing felt: the closure goes on
    cmds = np.array([cmd for cmd, _ in robot.calls])
    np.testing.assert_array_equal(cmds[:31], hand[:31])
    np.testing.assert_array_equal(cmds[:, [1, 3, 4]], hand[:, [1, 3, 4]])
    from sim.robot import actuator_ranges
    top = actuator_ranges()[:, 1]          # on at the rise's speed to the range
    t = np.arange(31, 60)
    for a, end in ((0, 0.5), (2, 1.0)):
        np.testing.assert_allclose(cmds[31:, a], np.minimum(end + end / 10 * (t - 30), top[a]))
        assert cmds[-1, a] == top[a] > end
    assert all(s is None for _, s in robot.calls)


@pytest.mark.parametrize("hold", ["force", "torque", "command"])
def test_closure_holds_from_the_step_after_the_set_point_is_read(hold):
    hand = _profile()
    c = TouchClosure(hand, _target(middle=0.0), min_force=0.15, hold=hold)
    robot = _Hand()
    felt = {0: 0.0, 2: 0.0}
    for t in range(len(hand)):
        c.command(t, robot)
        if t == 25:
            felt = {0: 4.0, 2: 10.0}        # index past its set point (5 N), thumb below
        elif t == 27:
            felt = {0: 4.0, 2: 2.5}
        c.observe(t, _reading(thumb=felt[0], index=felt[2]))
    cmds = np.array([cmd for cmd, _ in robot.calls])
    assert c.held_at.tolist() == [-1, -2, 25, -2, -2]
    np.testing.assert_array_equal(cmds[:26], hand[:26])
    if hold == "command":                   # kept where it was, full torque
        assert (cmds[26:, 2] == hand[25, 2]).all()
        assert c.effort_scale.tolist() == [1.0] * 5
    else:                                   # the goal goes on closing, the torque limit scaled
        np.testing.assert_array_equal(cmds[26:31, 2], hand[26:31, 2])
        assert (cmds[31:, 2] == hand[30, 2]).all()       # not on past the end once held
        scales = np.array([s[2] if s is not None else 1.0 for _, s in robot.calls])
        assert scales[26] == pytest.approx(0.5) and scales[25] == 1.0
        # force: 10 N read at step 26 -> 0.25; from step 27 on 2.5 N read -> x2 each step
        expected = 0.5 * (0.5 if hold == "force" else 1.0)
        assert scales[27] == pytest.approx(expected)
        if hold == "force":
            assert scales[28] == pytest.approx(0.5) and scales[29] == pytest.approx(1.0)
            assert scales[-1] == 1.0
    # the thumb never read 5 N: it closed on past the end of its command
    assert c.held_at[0] == -1 and cmds[35, 0] == pytest.approx(0.75)


def test_closure_refuses_bad_input():
    with pytest.raises(ValueError, match="anticipated touch"):
        TouchClosure(_profile(), np.zeros(12), 0.15)
    with pytest.raises(ValueError, match="anticipated touch"):
        TouchClosure(_profile(), np.full(15, np.nan), 0.15)
    with pytest.raises(ValueError, match="hold"):
        TouchClosure(_profile(), _target(), 0.15, hold="grip")
    with pytest.raises(ValueError, match="hand commands"):
        TouchClosure(np.zeros((10, 4)), _target(), 0.15)


def test_execute_touch_needs_a_target_and_a_known_controller(scene_config):
    from sim.executor import execute
    scene = scene_config("hardness")
    arm, hand = np.zeros((5, 7)), np.zeros((5, 5))
    with pytest.raises(ValueError, match="touch_target"):
        execute(scene, arm, hand, arm_kind="joints", controller="touch")
    with pytest.raises(ValueError, match="touch_target"):
        execute(scene, arm, hand, arm_kind="joints", touch_target=np.zeros(15))
    with pytest.raises(ValueError, match="unknown controller"):
        execute(scene, arm, hand, arm_kind="joints", controller="grip")


def _pad_forces(world) -> np.ndarray:
    """(5,) N: PyBullet's own reaction force of each pad's fixed joint, norm (the pad's 4 g
    weight, 0.04 N, left in)."""
    r = world.robot
    return np.array([np.linalg.norm(s[2][:3]) for s in world.p.getJointStates(r.body, r.pads)])


@pytest.mark.slow
def test_touch_closure_in_pybullet_presses_with_the_set_point(scene_world, first_demo):
    """A five-finger grasp of the hard body executed with half of its own final touch as the
    set point: every flexion servo holds at the first reading past its set point, PyBullet's
    motors then push within the scaled torque limits, and the pads' reaction forces end nearer
    the set points than the open-loop closure's; with no finger force-driven the execution is
    the position controller's, bit for bit."""
    from sim.executor import execute
    from sim.robot import ACTUATORS, actuator_coupling
    with scene_world("hardness") as world:
        demo = first_demo(world, 0)
        q, hand = demo.arrays["arm_joints"], demo.arrays["hand"]
        want = demo.arrays["tactile"][-1] * 0.5
        kw = dict(arm_kind="joints", sensor_noise="zero", seed=0, world=world)
        open_loop = execute(world.scene, q, hand, **kw)
        f_open = _pad_forces(world)
        res = execute(world.scene, q, hand, controller="touch", touch_target=want, **kw)
        f_touch = _pad_forces(world)
        r = world.robot
        # the motors' torques now, against the scaled limits (PyBullet's applied torques)
        joints = list(r.finger_targets(hand[-1]))
        applied = np.abs([s[3] for s in world.p.getJointStates(r.body, joints)])
        limits = np.array(r.joint_torque_limits(joints))
        nothing = execute(world.scene, q, hand, controller="touch",
                          touch_target=np.full(15, 10.0), **kw)     # 17 mN: no contact wanted
    cl = res.extra["closure"]
    held, set_point = np.array(cl["held_at"]), np.array(cl["set_point"])
    assert held.tolist()[1] == -2 and (held[[0, 2, 3, 4]] >= 0).all(), cl
    read = np.linalg.norm(res.tactile.reshape(len(res.tactile), 5, 3), axis=2) / 1000.0
    fingers = {0: [0], 2: [1], 3: [2], 4: [3, 4]}
    for a, ks in fingers.items():
        t = held[a]
        assert read[t, ks].sum() >= set_point[a] > read[t - 1, ks].sum(), ACTUATORS[a]
        # after holding, the goal never opens
        assert (np.diff(res.extra["hand_command"][t:, a]) >= 0).all()
    # each joint's actuator, from the coupling
    name = {j: n for n, j in r.finger_joints.items()}
    of = np.array([next(a for a, act in enumerate(ACTUATORS) if name[j] in actuator_coupling()[act])
                   for j in joints])
    scale = np.array(cl["last_step_effort_scale"])      # what the motors had in the last step
    assert (scale[[0, 2, 3, 4]] < 1.0).all()
    assert (applied <= scale[of] * limits * 1.0001 + 1e-9).all()
    err_touch = [abs(f_touch[ks].sum() - set_point[a]) / set_point[a] for a, ks in fingers.items()]
    err_open = [abs(f_open[ks].sum() - set_point[a]) / set_point[a] for a, ks in fingers.items()]
    assert np.mean(err_touch) < 0.5 * np.mean(err_open), (err_touch, err_open)
    assert np.mean(err_touch) < 0.35, err_touch
    np.testing.assert_array_equal(nothing.tactile, open_loop.tactile)
    np.testing.assert_array_equal(nothing.arm_joints, open_loop.arm_joints)
    np.testing.assert_array_equal(nothing.hand, open_loop.hand)


# ---- the optional finite-stiffness finger servos (scene.hand.servo_stiffness) ----------------
def test_servo_stiffness_keys_are_checked():
    from sim.config import HandConfig
    HandConfig(max_torque=0.3, pad_friction=0.5, servo_stiffness=1.0, servo_floor=0.3)
    with pytest.raises(ValueError, match="servo_stiffness"):
        HandConfig(max_torque=0.3, pad_friction=0.5, servo_stiffness=0.0)
    with pytest.raises(ValueError, match="servo_floor"):
        HandConfig(max_torque=0.3, pad_friction=0.5, servo_stiffness=1.0, servo_floor=1.5)


def test_finite_stiffness_servos_push_with_stiffness_times_error_in_pybullet(scene_dict):
    """With ``servo_stiffness`` K, every finger motor pushes, in the next physics step, with at
    most K |goal - angle| / sum m^2 of its actuator's multipliers (floor and limit apart):
    PyBullet's applied motor torques against that bound from PyBullet's joint angles."""
    from sim.config import SceneConfig
    from sim.robot import ARM_PARK, actuator_coupling
    from sim.scenes import World
    d = scene_dict("hardness")
    K, floor = 0.05, 0.1
    d = {**d, "hand": {**d["hand"], "servo_stiffness": K, "servo_floor": floor}}
    world = World.build(SceneConfig.from_dict(d))
    try:
        p, r = world.p, world.robot
        r.reset(ARM_PARK, np.zeros(5))             # turned away from the table
        goal = np.array([0.3, 0.2, 0.6, 0.4, 0.2])
        names = {j: n for n, j in r.finger_joints.items()}
        targets = r.finger_targets(goal)
        js = list(targets)
        limit = np.array(r.joint_torque_limits(js))
        norm = np.array([sum(m * m for m in next(c for c in actuator_coupling().values()
                                                if names[j] in c).values()) for j in js])
        seen_below_limit = 0
        for _ in range(20):
            q = np.array([s[0] for s in p.getJointStates(r.body, js)])
            r.command_hand(goal)
            p.stepSimulation()
            applied = np.abs([s[3] for s in p.getJointStates(r.body, js)])
            bound = np.clip(K * np.abs(np.array([targets[j] for j in js]) - q) / norm,
                            floor * limit, limit)
            assert (applied <= bound * (1 + 1e-6) + 1e-12).all()
            seen_below_limit += int((bound < limit * 0.999).any())
        assert seen_below_limit > 0       # the spring, not the limit, bounded some motors
    finally:
        world.close()
