"""scripts/demonstrator_floor.py: the re-timing helpers (properties) and, slow, one demo
re-planned with and without the transit's random bump."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "demonstrator_floor.py"


def _script():
    spec = importlib.util.spec_from_file_location("demonstrator_floor", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_retime_maps_the_mean_segments_onto_the_own_ones():
    floor = _script()
    own = np.array([0.0, 0.3, 0.5, 1.0])
    mean = np.array([0.0, 0.4, 0.55, 1.0])
    np.testing.assert_allclose(floor.retime(own, mean, mean), own)        # boundaries
    mid = (mean[:-1] + mean[1:]) / 2
    np.testing.assert_allclose(floor.retime(own, mean, mid), (own[:-1] + own[1:]) / 2)
    phase = np.linspace(0, 1, 50)
    np.testing.assert_allclose(floor.retime(own, own, phase), phase)      # own timing: itself
    assert np.all(np.diff(floor.retime(own, mean, phase)) > 0)            # monotone


def test_resample_is_exact_on_a_linear_path():
    floor = _script()
    path = np.stack([np.linspace(0, 2, 37), np.linspace(1, -1, 37)], -1)
    phase = np.linspace(0, 1, 200)
    np.testing.assert_allclose(floor.resample(path, phase),
                               np.stack([2 * phase, 1 - 2 * phase], -1), atol=1e-12)


@pytest.mark.slow
def test_replanned_demo_differs_by_at_most_the_bump_and_only_in_the_transit(scene_config):
    """Seeds planned with and without the bump: the same start and phases; where both transits
    are Cartesian, the flange paths part by no more than ``path_bump``, most at mid-transit
    (the bump's sin(pi s) profile), and run together from the approach on. (A transit that
    falls back to joint space, with or without the bump, is another path, not a bump.)"""
    from sim.demonstrator import nominal_pre_grasp_joints
    from sim.scenes import World
    floor = _script()
    scene = scene_config("hardness")
    world = World.build(scene)
    try:
        nominal = {0: nominal_pre_grasp_joints(world, 0)}
    finally:
        world.close()
    bumped = 0
    for seed in range(6):
        with_bump, without, bounds, same, _ = floor.plan_paths(scene, 0, seed, nominal,
                                                               joint_bend=False)
        if not same:
            continue
        n_t = int(bounds[1])
        gap = np.linalg.norm(with_bump - without, axis=1)
        assert gap[0] < 1e-9                          # the same start
        if 0 < gap.max() <= scene.path_bump:
            bumped += 1
            assert abs(int(gap.argmax()) - n_t / 2) <= 0.1 * n_t
            assert gap[n_t + 3:].max() < 1e-3         # the approach and the grasp: the same
    assert bumped >= 2


def test_joint_space_transit_tells_the_fallback_from_a_cartesian_transit():
    """The demonstrator's joint-space transit (minimum jerk plus sin(pi s) times one joint
    offset, with or without the offset) is recognised; the same path with a second bend
    (sin(2 pi s) times another offset) is not."""
    from sim.demonstrator import min_jerk
    floor = _script()
    rng = np.random.default_rng(0)
    n = 70
    q0, q1, dq = rng.normal(size=7), rng.normal(size=7), rng.normal(size=7) * 0.15
    s = min_jerk(n)[:, None]
    joint = q0 + s * (q1 - q0) + np.sin(np.pi * s) * dq
    arm_q = np.concatenate([q0[None], joint, np.repeat(joint[-1:], 40, 0)])
    assert floor.joint_space_transit(arm_q, n)
    plain = arm_q.copy()
    plain[1:n + 1] = q0 + s * (q1 - q0)
    assert floor.joint_space_transit(plain, n)
    twisted = arm_q.copy()
    twisted[1:n + 1] += np.sin(2 * np.pi * s) * rng.normal(size=7) * 0.05
    assert not floor.joint_space_transit(twisted, n)
