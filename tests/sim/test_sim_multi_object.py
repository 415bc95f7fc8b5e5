"""The multi_object scene: four objects, eight grasps; the three-finger ones leave ring and
little free."""
import numpy as np
import pytest

pytest.importorskip("pybullet")


@pytest.fixture(scope="module")
def world(scene_world):
    with scene_world("multi_object") as w:
        yield w


def test_scene_has_four_objects_and_two_grasps_each(world):
    cfg = world.scene
    assert len(world.objects) == 4
    per_object = {}
    for inter in cfg.interactions:
        per_object.setdefault(inter.object, []).append(inter.name)
    assert sorted(len(v) for v in per_object.values()) == [2, 2, 2, 2]


@pytest.mark.parametrize("label", [1, 5, 7])
def test_three_finger_grasps_leave_ring_and_little_free(world, first_demo, label):
    demo = first_demo(world, label, tries=8)
    force = np.linalg.norm(demo.arrays["tactile"][-1].reshape(5, 3), axis=1) / 1000.0
    assert force[3] < 0.05 and force[4] < 0.05
    assert (force[:3] > 0.15).all()
    assert demo.arrays["object_pose"].shape == (len(demo), 28)


def test_a_grasp_holding_another_object_than_the_target_fails(world, first_demo):
    """Replaying a bottle grasp's own joints holds the bottle: with the bottle as target it
    succeeds, with the carton as target it fails and names the bottle (PyBullet's contacts)."""
    from sim.executor import execute
    demo = first_demo(world, 0, tries=8)
    obj = world.scene.interactions[0].object
    other = next(o for o in world.objects if o != obj)
    run = dict(arm_kind="joints", sensor_noise="zero", world=world)
    ok = execute(world.scene, demo.arrays["arm_joints"], demo.arrays["hand"], target=obj, **run)
    assert ok.grasped, ok.failure
    assert sum(world.contacts_with(obj).values()) > 0.3
    wrong = execute(world.scene, demo.arrays["arm_joints"], demo.arrays["hand"], target=other,
                    **run)
    assert not wrong.grasped and wrong.failure == f"held the {obj}, not the {other}"
    with pytest.raises(ValueError, match="unknown target object"):
        execute(world.scene, demo.arrays["arm_joints"], demo.arrays["hand"], target="cup",
                **run)
