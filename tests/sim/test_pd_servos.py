"""The torque-controlled PD finger servos and the reflected inertia (``scene.hand.servo_damping``,
``scene.hand.finger_armature``), checked against PyBullet's own dynamics."""
import numpy as np
import pytest

PD = {"actuator_torque": 1.0, "servo_stiffness": 1.0, "servo_damping": 0.03,
      "finger_armature": 1e-4}


def _world(scene_dict, **hand):
    from sim.config import SceneConfig
    from sim.scenes import World
    d = scene_dict("hardness")
    return World.build(SceneConfig.from_dict({**d, "hand": {**d["hand"], **PD, **hand}}))


def test_pd_servo_keys_are_checked():
    from sim.config import HandConfig
    HandConfig(max_torque=0.3, pad_friction=0.5, servo_stiffness=1.0, servo_damping=0.0)
    with pytest.raises(ValueError, match="servo_damping"):
        HandConfig(max_torque=0.3, pad_friction=0.5, servo_damping=0.01)
    with pytest.raises(ValueError, match="servo_damping"):
        HandConfig(max_torque=0.3, pad_friction=0.5, servo_stiffness=1.0, servo_damping=-1.0)
    with pytest.raises(ValueError, match="finger_armature"):
        HandConfig(max_torque=0.3, pad_friction=0.5, finger_armature=-1e-4)
    with pytest.raises(ValueError, match="phalanx_stiffness needs a phalanx_damping"):
        HandConfig(max_torque=0.3, pad_friction=0.5, phalanx_stiffness=2e4)


def test_phalanx_skin_and_pads_are_soft_contacts_in_pybullet(scene_dict):
    """``phalanx_stiffness`` makes every finger link a soft contact, the pads keep theirs and
    the palm and arm stay rigid (PyBullet's own dynamics info: stiffness, damping)."""
    world = _world(scene_dict, pad_stiffness=3000.0, pad_damping=20.0,
                   phalanx_stiffness=2e4, phalanx_damping=50.0)
    try:
        p, r = world.p, world.robot
        for j in r.finger_joints.values():
            info = p.getDynamicsInfo(r.body, j)
            assert (info[9], info[8]) == pytest.approx((2e4, 50.0))   # stiffness, damping
        for j in r.pads:
            assert p.getDynamicsInfo(r.body, j)[9] == pytest.approx(3000.0)
        palm = next(j for j in range(p.getNumJoints(r.body))
                    if p.getJointInfo(r.body, j)[12].decode() == "palm")
        for j in [palm, *r.arm]:
            assert p.getDynamicsInfo(r.body, j)[9] < 0          # rigid (PyBullet: -1)
    finally:
        world.close()


def test_armature_is_added_to_every_finger_links_inertia(scene_dict):
    plain, heavy = _world(scene_dict, finger_armature=None), _world(scene_dict)
    try:
        for j in plain.robot.finger_joints.values():
            a = np.array(plain.p.getDynamicsInfo(plain.robot.body, j)[2])
            b = np.array(heavy.p.getDynamicsInfo(heavy.robot.body, j)[2])
            np.testing.assert_allclose(b - a, PD["finger_armature"], rtol=1e-6)
        for j in plain.robot.arm:           # the arm keeps its own
            np.testing.assert_array_equal(plain.p.getDynamicsInfo(plain.robot.body, j)[2],
                                          heavy.p.getDynamicsInfo(heavy.robot.body, j)[2])
    finally:
        plain.close()
        heavy.close()


def test_pd_servos_settle_where_the_spring_carries_the_weight(scene_dict):
    """In free air the fingers come to rest (no chatter) where each joint's spring torque
    K_j (goal - q), K_j = K / sum m^2, balances gravity as PyBullet's inverse dynamics gives it at
    the rest posture."""
    from sim.robot import ARM_PARK, actuator_coupling
    world = _world(scene_dict)
    try:
        p, r = world.p, world.robot
        r.reset(ARM_PARK, np.zeros(5))               # turned away from the table, nothing near
        r.command_arm(ARM_PARK)
        goal = np.array([0.5, 0.6, 0.7, 0.5, 0.6])
        r.command_hand(goal)
        for _ in range(960):                         # 2 s
            r.servo_step()
            p.stepSimulation()
        names = {j: n for n, j in r.finger_joints.items()}
        targets = r.finger_targets(goal)
        js = list(targets)
        states = p.getJointStates(r.body, js)
        q = np.array([s[0] for s in states])
        assert np.abs([s[1] for s in states]).max() < 1e-3     # at rest
        norm = np.array([sum(m * m for m in next(c for c in actuator_coupling().values()
                                                if names[j] in c).values()) for j in js])
        spring = PD["servo_stiffness"] / norm * (np.array([targets[j] for j in js]) - q)
        movable = [j for j in range(p.getNumJoints(r.body))
                   if p.getJointInfo(r.body, j)[2] != p.JOINT_FIXED]
        pos = [p.getJointState(r.body, j)[0] for j in movable]
        tau = p.calculateInverseDynamics(r.body, pos, [0.0] * len(pos), [0.0] * len(pos))
        gravity = np.array([tau[movable.index(j)] for j in js])
        assert np.abs(gravity).max() > 1e-3                    # the weight does load them
        np.testing.assert_allclose(spring, gravity, atol=2e-4)
    finally:
        world.close()
