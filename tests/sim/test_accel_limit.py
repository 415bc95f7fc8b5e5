"""The executor's acceleration-limited timing (``execute(max_joint_accel=...)``,
:func:`sim.executor.retime_accel`): the joint path is followed in order on a C2 curve through
its waypoints, within the speed and acceleration limits, never ahead of the motion's timing;
and in PyBullet a joint path that reverses sharply, which PyBullet's saturated position motors
follow with a swing of the wrist, is executed without it."""
import numpy as np
import pytest
from scipy.interpolate import CubicSpline

from sim.executor import retime_accel

DT = 1 / 60


def _rates(q: np.ndarray) -> tuple[float, float]:
    """The largest joint speed and acceleration of commands sampled every DT (differences)."""
    v = np.diff(q, axis=0) / DT
    return float(np.abs(v).max()), float(np.abs(np.diff(v, axis=0) / DT).max())


def _cusp(T: int = 100) -> np.ndarray:
    """Joint 1 out and back at full speed (a reversal within one step), joint 4 steadily."""
    s = np.linspace(0, 1, T)
    q = np.zeros((T, 7))
    q[:, 0] = 1.5 * (1 - np.abs(2 * s - 1))
    q[:, 3] = s
    return q


@pytest.mark.parametrize("name", ["cusp", "random", "ramp_and_hold"])
def test_limits_path_order_and_timing(name):
    """Within the speed limit; within the acceleration limit up to what sampling a C2 curve
    every DT adds (at most 1.7x on these paths, against 3.7-28x without); the samples lie on the
    cubic spline through the waypoints (scipy), in order, at most one motion step per step;
    start and end where the motion does; the hand at the same place on its polyline."""
    rng = np.random.default_rng(0)
    T = 100
    q = {"cusp": _cusp(T), "random": np.cumsum(rng.normal(0, 0.05, (T, 7)), axis=0),
         "ramp_and_hold": np.zeros((T, 7))}[name]
    if name == "ramp_and_hold":
        q[20:60, 1] = np.linspace(0, 1, 40)
        q[60:, 1] = 1.0
    hand = np.linspace(0, 1, T)[:, None] * np.linspace(0.2, 1, 5)
    vmax, amax = 6.0, 25.0
    q2, h2, place = retime_accel(q, hand, vmax, amax, DT)
    speed, accel = _rates(q2)
    assert speed <= vmax * 1.01
    assert accel <= 1.7 * amax
    assert _rates(q)[1] > 3 * amax                      # the path itself: a far larger demand
    assert np.allclose(q2, CubicSpline(np.arange(T), q, axis=0)(place), atol=1e-12, rtol=0)
    steps = np.diff(place)
    assert (steps >= 0).all() and (steps <= 1 + 1e-9).all()
    assert place[0] == 0 and place[-1] == T - 1
    assert np.array_equal(q2[0], q[0]) and np.array_equal(q2[-1], q[-1])
    idx = np.minimum(np.floor(place).astype(int), T - 2)
    assert np.allclose(h2, hand[idx] + (place - idx)[:, None] * (hand[idx + 1] - hand[idx]))


def test_a_smooth_slow_motion_keeps_its_timing():
    """A minimum-jerk motion far inside both limits takes (nearly) its own number of steps: the
    limit only slows what exceeds it."""
    T = 120
    s = np.linspace(0, 1, T)
    mj = 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5
    q = np.outer(mj, [0.3, 0.2, 0.1, 0.2, 0.3, 0.1, 0.2])
    q2, _, place = retime_accel(q, np.zeros((T, 5)), 6.0, 25.0, DT)
    assert T <= len(q2) <= T + 3
    assert np.abs(place - np.interp(np.arange(len(q2)), np.arange(T), np.arange(T))).max() < 3


def test_a_lower_limit_takes_longer():
    q = _cusp()
    hand = np.zeros((len(q), 5))
    steps = [len(retime_accel(q, hand, 6.0, a, DT)[0]) for a in (50.0, 25.0, 10.0)]
    assert steps[0] < steps[1] < steps[2]


def test_bad_limits_are_refused():
    q, hand = _cusp(), np.zeros((100, 5))
    with pytest.raises(ValueError, match="max_joint_accel"):
        retime_accel(q, hand, 6.0, 0.0, DT)
    with pytest.raises(ValueError, match="max_joint_accel"):
        retime_accel(q, hand, 6.0, float("nan"), DT)
    with pytest.raises(ValueError, match="max_joint_speed"):
        retime_accel(q, hand, -1.0, 25.0, DT)


pytest.importorskip("pybullet")


@pytest.fixture(scope="module")
def free_scene(scene_config):
    """The hardness scene with its objects moved far away: the arm alone, in free space."""
    from sim.placement import placed_scene
    scene = scene_config("hardness")
    return placed_scene(scene, {o.name: (3.0 + i, 3.0, 0.0) for i, o in enumerate(scene.objects)})


def test_a_sharp_reversal_is_executed_without_the_wrist_swinging(free_scene):
    """PyBullet's own joint states: a path that reverses joints 1, 5 and 6 within one step (at
    4.8, 3.2 and 2.4 rad/s, inside the speed limit) leaves a joint more than 0.3 rad off its
    command with the speed limit alone (the saturated motors overshoot and swing; 0.65 rad
    measured), and within 0.05 rad with the acceleration limit, which slows the reversal."""
    from sim.executor import execute
    from sim.robot import ARM_HOME
    T = 30
    tri = 1 - np.abs(2 * np.linspace(0, 1, T) - 1)
    q = np.tile(np.asarray(ARM_HOME, dtype=float), (T + 30, 1))    # then 0.5 s at rest
    q[:T, 0] += 1.2 * tri
    q[:T, 4] += 0.8 * tri
    q[:T, 5] -= 0.6 * tri
    hand = np.zeros((len(q), 5))
    run = dict(arm_kind="joints", sensor_noise="zero", seed=0, max_joint_speed=6.0)
    lags = {}
    for accel in (None, 25.0):
        res = execute(free_scene, q, hand, max_joint_accel=accel, **run)
        info = res.extra["retimed"]
        cmd = np.asarray(res.extra["arm_command"])
        lags[accel] = float(np.abs(cmd - np.asarray(info["arm_joints"])).max())
        assert info["max_joint_accel"] == accel
    assert lags[None] > 0.3 and lags[25.0] < 0.05, lags
