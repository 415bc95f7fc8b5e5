"""sim.placement: objects moved per demonstration, measured by motion capture, executed there."""
import dataclasses
import math

import numpy as np
import pytest

pytest.importorskip("pybullet")

from sim import placement
from sim.config import PlacementConfig, SceneConfig

MOVED = {"x": [-0.05, 0.05], "y": [-0.05, 0.05], "yaw_deg": [-20, 20]}


def _moved(scene_dict, name: str, **keys) -> SceneConfig:
    return SceneConfig.from_dict({**scene_dict(name), **keys})


def test_placement_config_is_checked(scene_dict):
    with pytest.raises(ValueError, match=r"scene.placement: x: lo 0.1 > hi 0.0"):
        _moved(scene_dict, "hardness", placement={"x": [0.1, 0.0]})
    with pytest.raises(ValueError, match="distance replaces x and y"):
        _moved(scene_dict, "hardness", placement={"x": [0, 0.1], "distance": [0.06, 0.1]})
    with pytest.raises(ValueError, match=r"scene.placement.yaw: unknown key"):
        _moved(scene_dict, "hardness", placement={"yaw": [0, 1]})
    with pytest.raises(ValueError, match="noise must be >= 0"):
        _moved(scene_dict, "hardness", mocap={"position": -1.0})
    scene = _moved(scene_dict, "hardness", placement=MOVED,
                   test_placement={"distance": [0.06, 0.1]})
    assert scene.moved and scene.split_placement("train").x == (-0.05, 0.05)
    assert scene.split_placement("test").distance == (0.06, 0.1)
    fixed = SceneConfig.from_dict(scene_dict("hardness"))
    assert not fixed.moved and fixed.split_placement("test") is None
    assert _moved(scene_dict, "hardness", placement=MOVED).split_placement("test") == \
        PlacementConfig(x=(-0.05, 0.05), y=(-0.05, 0.05), yaw_deg=(-20.0, 20.0))


def test_placements_are_drawn_in_range_and_collision_free(scene_dict):
    """Offsets in their ranges (and spread over them); in the placed world (PyBullet's own
    geometry) no object or stand comes within 1 cm of another object's."""
    from sim.scenes import World
    scene = _moved(scene_dict, "multi_object", placement=MOVED)
    base = placement.nominal(scene)
    rng = np.random.default_rng(0)
    offsets = []
    for i in range(30):
        poses = placement.draw(scene, scene.placement, rng)
        offsets += [poses[k] - base[k] for k in base]
        if i % 10:
            continue
        world = World.build(placement.placed_scene(scene, poses))
        try:
            for name, pose in poses.items():     # the world has the objects where drawn
                pos, q = world.p.getBasePositionAndOrientation(world.objects[name].body)
                yaw = world.p.getEulerFromQuaternion(q)[2]
                np.testing.assert_allclose(pos[:2], pose[:2], atol=2e-4)   # settled on it
                assert math.cos(yaw - pose[2]) > math.cos(2e-3)
            bodies = [o.body for o in world.objects.values()]
            for i, a in enumerate(bodies):
                for b in bodies[i + 1:]:
                    assert not world.p.getClosestPoints(a, b, placement.CLEARANCE)
        finally:
            world.close()
    off = np.array(offsets)
    lim = np.array([0.05, 0.05, math.radians(20)])
    assert (np.abs(off) <= lim + 1e-12).all()
    assert (np.abs(off).max(axis=0) > 0.6 * lim).all()       # not all bunched at the centre


def test_overlapping_placements_are_redrawn_and_impossible_ones_refused(scene_dict):
    d = scene_dict("multi_object")
    objs = [dict(o) for o in d["objects"]]
    objs[1]["position"] = [objs[0]["position"][0] + 0.09, objs[0]["position"][1]]  # stands 1 cm
    scene = SceneConfig.from_dict({**d, "objects": objs})
    near = PlacementConfig(x=(-0.03, 0.03))
    rng = np.random.default_rng(1)
    for _ in range(5):
        poses = placement.draw(scene, near, rng)
        assert poses["carton"][0] - poses["bottle"][0] > 0.08 + placement.CLEARANCE - 1e-9
    objs[1]["position"] = list(objs[0]["position"])             # the same place: never free
    with pytest.raises(RuntimeError, match="no collision-free placement"):
        placement.draw(SceneConfig.from_dict({**d, "objects": objs}), near, rng, max_draws=20)


def test_distance_placement_lies_in_its_annulus(scene_dict):
    scene = _moved(scene_dict, "hardness", placement={"distance": [0.06, 0.1]})
    rng = np.random.default_rng(2)
    base = placement.nominal(scene)["toy"]
    off = np.array([placement.draw(scene, scene.placement, rng)["toy"] - base
                    for _ in range(400)])
    r = np.hypot(off[:, 0], off[:, 1])
    assert r.min() >= 0.06 and r.max() <= 0.1 and (off[:, 2] == 0).all()
    angle = np.arctan2(off[:, 1], off[:, 0])
    counts = np.histogram(angle, bins=4, range=(-np.pi, np.pi))[0]
    assert counts.min() > 70            # every direction (expected 100 each)


def test_measured_placement_is_truth_plus_noise_of_the_stated_size(scene_dict):
    """Mean error ~ 0 and standard deviations as configured (4000 draws: the sample sd is
    within 5 % of the true one far beyond 4 sigma)."""
    scene = _moved(scene_dict, "multi_object", placement=MOVED,
                   mocap={"position": 0.002, "yaw_deg": 1.0})
    truth = placement.nominal(scene)
    rng = np.random.default_rng(3)
    err = np.array([placement.measure(scene, truth, rng)["mug"] - truth["mug"]
                    for _ in range(4000)])
    sd = np.array([0.002, 0.002, math.radians(1.0)])
    assert (np.abs(err.mean(axis=0)) < 4 * sd / math.sqrt(4000)).all()
    np.testing.assert_allclose(err.std(axis=0), sd, rtol=0.05)
    assert abs(np.corrcoef(err.T)[0, 1]) < 0.1
    still = _moved(scene_dict, "hardness", placement=MOVED, mocap={"position": 0, "yaw_deg": 0})
    p = placement.nominal(still)
    assert (placement.measure(still, p, rng)["toy"] == p["toy"]).all()


def _record(scene: SceneConfig, label: int, split: str = "train", noise: str = "default"):
    """Demo ``label`` (index = label) of ``split`` as sim.record's workers record it."""
    from sim import record
    record._init_worker(scene)
    out = record._run_job((label, label, 0, split, noise))
    return out["seed"], out["arrays"]


def test_zero_placement_records_the_fixed_scenes_demos_bit_for_bit(scene_dict):
    """A placement of zero width draws nothing the demonstrator sees: its demo is the fixed
    scene's, bit for bit, plus the placement context (the nominal pose, measured)."""
    fixed = SceneConfig.from_dict(scene_dict("hardness"))
    zero = _moved(scene_dict, "hardness", placement={"x": [0, 0], "y": [0, 0], "yaw_deg": [0, 0]})
    seed_a, a = _record(fixed, 2)
    seed_b, b = _record(zero, 2)
    assert seed_a == seed_b
    assert sorted(a) == sorted(k for k in b if not k.startswith(("context_", "placement_")))
    assert not any(k.startswith(("context_", "placement_")) for k in a)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    T = len(b["tactile"])
    truth, seen = b["placement_toy"], b["context_toy"]
    assert truth.shape == seen.shape == (T, 3) and (truth == truth[0]).all()
    assert (seen == seen[0]).all()
    np.testing.assert_array_equal(truth[0], [0.5, 0.0, 0.0])
    assert 0 < np.abs(seen[0] - truth[0]).max() < 5 * math.radians(0.5)


@pytest.mark.slow
def test_the_demonstrator_grasps_the_moved_object(scene_dict):
    """A demo in the moved world holds the toy where it stands: its final flange position moves
    with the toy, and relative to the toy's frame it lies where the same demo's (same seed, same
    grasp variation) lies in the fixed scene."""
    scene = _moved(scene_dict, "hardness", placement={"x": [0.04, 0.04], "y": [-0.04, -0.04],
                                                      "yaw_deg": [20, 20]})
    seed_m, m = _record(scene, 0, noise="zero")
    seed_f, f = _record(SceneConfig.from_dict(scene_dict("hardness")), 0, noise="zero")
    assert seed_m == seed_f
    np.testing.assert_allclose(m["placement_toy"][0], [0.54, -0.04, math.radians(20)], atol=1e-15)
    c, s = math.cos(math.radians(20)), math.sin(math.radians(20))
    R = np.array([[c, -s], [s, c]])
    end_m, end_f = m["arm_pose"][-1, :2], f["arm_pose"][-1, :2]
    in_toy = R.T @ (end_m - np.array([0.54, -0.04]))
    assert np.linalg.norm(end_m - end_f) > 0.03                  # it went elsewhere ...
    assert np.linalg.norm(in_toy - (end_f - [0.5, 0.0])) < 0.01  # ... to the same grasp


def test_the_executor_places_the_objects_and_starts_the_robot(scene_dict):
    """PyBullet's own state: the objects stand at the given placement from the first step, and
    a robot started at ``start`` is there at step 0 and blends into the motion."""
    from sim.executor import execute
    from sim.robot import ARM_HOME
    scene = scene_dict("multi_object")
    poses = placement.nominal(SceneConfig.from_dict(scene))
    poses = {k: v + np.array([0.03, -0.02, math.radians(15)]) for k, v in poses.items()}
    q = np.tile(ARM_HOME, (40, 1))
    start = (ARM_HOME + np.array([0.3, 0.0, 0.0, 0.2, 0.0, 0.0, 0.0]), np.full(5, 0.2))
    res = execute(scene, q, np.zeros((40, 5)), arm_kind="joints", sensor_noise="zero",
                  placement=poses, start=start)
    names = [o["name"] for o in scene["objects"]]
    for k, name in enumerate(names):
        pose = res.extra["object_pose"][0, 7 * k:7 * k + 7]
        w, x, y, z = pose[3:]
        yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        assert math.cos(yaw - poses[name][2]) > math.cos(math.radians(0.5))
        np.testing.assert_allclose(pose[:2], poses[name][:2], atol=1e-3)
    np.testing.assert_allclose(res.arm_joints[0], start[0], atol=0.02)
    np.testing.assert_array_equal(res.extra["hand_command"][0], start[1])
    np.testing.assert_allclose(res.arm_joints[-1], ARM_HOME, atol=0.02)   # blended in
    fixed = execute(scene, q, np.zeros((40, 5)), arm_kind="joints", sensor_noise="zero")
    np.testing.assert_allclose(fixed.extra["object_pose"][0, :2],
                               placement.nominal(SceneConfig.from_dict(scene))["bottle"][:2],
                               atol=1e-3)
    with pytest.raises(ValueError, match="start wants"):
        execute(scene, q, np.zeros((40, 5)), arm_kind="joints", start=(ARM_HOME, np.zeros(3)))
