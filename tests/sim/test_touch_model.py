"""scripts/touch_model.py: its leave-one-out R^2 against the closed form, its path shift against
PyBullet's own kinematics, and the whole script on a tiny recording (slow)."""
import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


def _script():
    spec = importlib.util.spec_from_file_location("touch_model", ROOT / "scripts" / "touch_model.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["touch_model"] = mod
    spec.loader.exec_module(mod)
    return mod


def test_loo_r2_matches_the_hat_matrix_closed_form():
    pytest.importorskip("sklearn")
    from sklearn.linear_model import LinearRegression
    tm = _script()
    rng = np.random.default_rng(3)
    X = rng.normal(size=(20, 4))
    Y = X @ rng.normal(size=(4, 2)) + 0.5 * rng.normal(size=(20, 2))
    # PRESS of least squares with an intercept: residual_i / (1 - h_ii)
    A = np.column_stack([np.ones(20), X])
    H = A @ np.linalg.solve(A.T @ A, A.T)
    res = Y - H @ Y
    press = ((res / (1 - np.diag(H))[:, None]) ** 2).sum(0)
    want = 1 - press / ((Y - Y.mean(0)) ** 2).sum(0)
    np.testing.assert_allclose(tm.loo_r2(X, Y, LinearRegression()), want, rtol=1e-9)
    # the mean alone scores 1 - (n / (n - 1))^2 under leave-one-out
    from sklearn.dummy import DummyRegressor
    np.testing.assert_allclose(tm.loo_r2(X, Y, DummyRegressor()), 1 - (20 / 19) ** 2, rtol=1e-9)


def test_spread_takes_demos_in_turn_per_interaction():
    tm = _script()

    class D:
        def __init__(self, label):
            self.label = label
    demos = [D(0), D(0), D(0), D(1), D(2), D(2)]
    assert [d.label for d in tm.spread(demos, 5)] == [0, 1, 2, 0, 2]
    assert len(tm.spread(demos, 99)) == 6


@pytest.mark.slow
def test_path_shift_moves_the_flange_by_dx_in_pybullet(scene_world):
    tm = _script()
    from sim.robot import ARM_HOME
    q = np.stack([ARM_HOME, ARM_HOME + 0.1, ARM_HOME - 0.1])
    dx = np.array([0.0006, -0.0003, 0.0008])
    q2, err = tm.shift_path(q, dx)
    assert err < 1e-10
    with scene_world("hardness") as world:
        r = world.robot
        for a, b in zip(q, q2):
            r.reset(a, np.zeros(5))
            p0 = np.array(world.p.getLinkState(r.body, r.flange, computeForwardKinematics=1)[4])
            o0 = world.p.getLinkState(r.body, r.flange, computeForwardKinematics=1)[5]
            r.reset(b, np.zeros(5))
            p1 = np.array(world.p.getLinkState(r.body, r.flange, computeForwardKinematics=1)[4])
            o1 = world.p.getLinkState(r.body, r.flange, computeForwardKinematics=1)[5]
            np.testing.assert_allclose(p1 - p0, dx, atol=2e-6)     # PyBullet's float32 states
            np.testing.assert_allclose(o1, o0, atol=1e-6)              # orientation kept


@pytest.mark.slow
def test_touch_model_script_on_a_tiny_recording(tmp_path):
    pytest.importorskip("sklearn")
    tm = _script()
    res = tm.main(["--scenes", "hardness", "--root", str(tmp_path), "--smooth-demos", "1",
                   "--directions", "1", "--replay-demos", "1", "--eps", "0", "--mm", "0",
                   "--measures", "smooth", "replay", "info", "cond", "variation",
                   "--override", "data.demos_per_interaction=4", "scene.n_test=1",
                   "--json", str(tmp_path / "out.json")])["hardness"]
    # the same commands in a fresh world give the same touch, bit for bit
    assert res["smoothness"]["per_eps_N"]["max"] == 0.0
    assert res["smoothness"]["per_mm_N"]["max"] == 0.0
    # the sensor noise draws leave the physics alone: the zero-noise re-recording is the demo
    assert res["replay"]["rerecorded_joints_max_diff_rad"] == 0.0
    assert res["replay"]["zero_joints"]["n"] == 5
    assert set(res["information"]) == {"left_hard", "right_hard", "top_soft"}
    assert all(row["n"] == 4 for row in res["information"].values())
    c = res["conditioning"]
    assert c["n_components"] == 3 and c["n_test"] == 1
    assert np.isfinite(c["arm_position_cm"]["posterior"])
    assert (tmp_path / "out.json").is_file()
    # the grasp re-drawn from each demo's seed is the one PyBullet's arm reached
    v = res["variation"]
    assert v["grasp_pose_vs_recorded_mm"]["n"] == 12 and v["grasp_pose_vs_recorded_mm"]["max"] < 1.0
    assert set(v) - {"grasp_pose_vs_recorded_mm"} == {"left_hard", "right_hard", "top_soft"}
    assert all(set(row["from_touch"]) == {"along", "shift", "depth", "yaw", "tilt_a", "tilt_b"}
               for k, row in v.items() if k != "grasp_pose_vs_recorded_mm")


# ---- readings that are not touch (sim.tactile) ---------------------------------------------
@pytest.mark.slow
def test_pad_levers_match_pybullet_link_frames(scene_world):
    """The levers of the motors' force ceiling against PyBullet's joint axes and pad centres."""
    from sim.robot import FINGERS, pad_levers
    with scene_world("hardness") as world:
        p, r = world.p, world.robot
        r.reset(np.zeros(7), np.zeros(5))
        names = {p.getJointInfo(r.body, j)[1].decode(): j for j in range(p.getNumJoints(r.body))}
        for k, finger in enumerate(FINGERS):
            centre = np.array(p.getLinkState(r.body, r.pads[k])[0])     # the pad's centre of mass
            got = []
            for part in ("proximal", "medial", "distal"):
                s = p.getLinkState(r.body, names[f"{finger}_{part}"])
                o = np.array(s[4])
                z = np.array(p.getMatrixFromQuaternion(s[5])).reshape(3, 3)[:, 2]
                v = centre - o
                got.append(np.linalg.norm(v - np.dot(v, z) * z))
            np.testing.assert_allclose(got, pad_levers()[finger], atol=1e-6)


def _free_sensors(world):
    from sim.tactile import TactileSensors
    world.reset()
    return TactileSensors(world.robot, "zero")


@pytest.mark.slow
def test_a_reading_with_nothing_in_contact_is_a_failure(scene_world, monkeypatch):
    from sim.tactile import PHANTOM_N
    with scene_world("hardness") as world:
        s = _free_sensors(world)
        assert not s.touching().any()                 # the parked robot touches nothing
        for _ in range(3):                            # a quiet step: the pads' weight only
            world.p.stepSimulation()
            s.accumulate()
        s.read()
        assert s.failure() is None
        # a synthetic reading of 2 N on the little finger's pad, nothing in contact
        real = s._reaction
        bump = np.zeros(15)
        bump[12:15] = [0.0, 2.0, 0.0]
        monkeypatch.setattr(s, "_reaction", lambda: real() + bump)
        world.p.stepSimulation()
        s.accumulate()
        s.read()
        msg = s.failure()
        assert msg is not None and "little" in msg and "step 1" in msg and "nothing" in msg
        # just under the threshold: not flagged
        s2 = _free_sensors(world)
        bump2 = np.zeros(15)
        bump2[4] = PHANTOM_N * 0.9
        monkeypatch.setattr(s2, "_reaction", lambda: s2.__class__._reaction(s2) + bump2)
        world.p.stepSimulation()
        s2.accumulate()
        s2.read()
        assert s2.failure() is None


@pytest.mark.slow
def test_a_reading_above_the_motors_ceiling_is_a_failure_even_in_contact(scene_world,
                                                                          monkeypatch):
    with scene_world("hardness") as world:
        s = _free_sensors(world)
        monkeypatch.setattr(s, "touching", lambda: np.ones(5, dtype=bool))
        world.p.stepSimulation()
        s.accumulate()
        s.read()
        assert s.failure() is None                    # in contact, and small: touch
        f = np.zeros(15)
        f[3:6] = [0.0, 0.0, 1.2 * s.force_limit[1]]
        monkeypatch.setattr(s, "_reaction", lambda: f)
        world.p.stepSimulation()
        s.accumulate()
        s.read()
        assert "index" in s.failure() and "ceiling" in s.failure()


@pytest.mark.slow
def test_recorded_demos_have_no_phantom_forces(scene_config):
    """Recorded demos re-simulated with the contacts read apart from the sensors."""
    tm = _script()
    from sim.record import generate
    scene = scene_config("hardness")
    demos, info = generate(scene, "train", seed=0, demos_per_interaction=1, sensor_noise="zero",
                           progress=False)
    res = tm.phantom_scan(scene, demos)
    assert res["n_demos"] == 3 and res["rerecord_failed"] == 0 and res["all_same_joints"]
    assert res["demos_with_phantom"] == 0 and res["demos_over_limit"] == 0
    assert res["max_N"] > 1.0                        # the grasps did press


@pytest.mark.slow
def test_the_hardness_demo_that_jerked_the_arm_is_now_smooth_and_clean(scene_config):
    """Train demo 20 of seed 0 (world 2) jumped 0.26 rad in one step between transit and
    approach and read 0.59 N on the thumb with nothing in contact; its seed now records a
    demo without either."""
    from sim.demonstrator import demonstrate
    from sim.record import demo_seed
    from sim.scenes import World
    scene = scene_config("hardness")
    world = World.build(scene)
    try:
        demo, failure, _ = demonstrate(world, 1, demo_seed(0, "train", 20, 0), "zero")
    finally:
        world.close()
    assert failure is None
    step = np.abs(np.diff(demo.arrays["arm_joints"], axis=0)).max()
    assert step < 0.1                                 # rad per recorded step (1/60 s)


# ---- the optional servo and pad model (sim.robot, conf keys scene.hand.*) --------------------
def test_servo_shares_do_the_work_of_one_actuator_torque():
    """Joint torques in the shares do the actuator torque's work on the coupled motion."""
    from sim.robot import actuator_coupling, servo_shares
    share = servo_shares()
    for a, joints in actuator_coupling().items():
        assert sum(m * share[j] for j, m in joints.items()) == pytest.approx(1.0, abs=1e-12)
        # and they are the least-norm such torques: proportional to the multipliers
        ratios = {share[j] / m for j, m in joints.items()}
        assert max(ratios) - min(ratios) < 1e-12


def test_hand_keys_are_checked():
    from sim.config import HandConfig
    HandConfig(max_torque=0.3, pad_friction=0.5, actuator_torque=0.5, pad_stiffness=3000.0,
               pad_damping=20.0)
    with pytest.raises(ValueError, match="pad_damping"):
        HandConfig(max_torque=0.3, pad_friction=0.5, pad_stiffness=3000.0)
    with pytest.raises(ValueError, match="actuator_torque"):
        HandConfig(max_torque=0.3, pad_friction=0.5, actuator_torque=0.0)
    with pytest.raises(ValueError, match="servo_gain"):
        HandConfig(max_torque=0.3, pad_friction=0.5, servo_gain=0.0)


@pytest.mark.slow
def test_servo_and_pad_keys_reach_pybullet(scene_dict):
    from sim.config import SceneConfig
    from sim.robot import actuator_coupling
    from sim.scenes import World
    d = scene_dict("hardness")
    d = {**d, "hand": {**d["hand"], "actuator_torque": 0.52, "pad_stiffness": 3000.0,
                       "pad_damping": 20.0, "pad_friction": 0.8}}
    world = World.build(SceneConfig.from_dict(d))
    try:
        p, r = world.p, world.robot
        for j in r.pads:
            info = p.getDynamicsInfo(r.body, j)
            assert info[1] == pytest.approx(0.8)                  # lateral friction
            assert (info[8], info[9]) == (pytest.approx(20.0), pytest.approx(3000.0))
        names = {j: n for n, j in r.finger_joints.items()}
        js = list(r.finger_targets(np.zeros(5)))
        for j, tau in zip(js, r.joint_torque_limits(js)):
            n = names[j]
            mult = next(c for c in actuator_coupling().values() if n in c)
            want = 0.52 * mult[n] / sum(m * m for m in mult.values())
            want *= d["hand"]["thumb_factor"] if n.startswith("thumb") else 1.0
            assert tau == pytest.approx(want, rel=1e-12)
    finally:
        world.close()
