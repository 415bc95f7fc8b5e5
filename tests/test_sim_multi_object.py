"""The multi_object scene: four objects, eight grasps; the three-finger ones leave ring and
little free."""
import numpy as np
import pytest
import torch

pytest.importorskip("pybullet")
from omegaconf import OmegaConf

from sim.demonstrator import demonstrate
from sim.scenes import World

SCENE = "conf/scene/multi_object.yaml"


@pytest.fixture(scope="module")
def world():
    torch.set_num_threads(1)
    w = World.build(OmegaConf.load(SCENE))
    yield w
    w.close()


def test_scene_has_four_objects_and_two_grasps_each(world):
    cfg = world.scene_cfg
    assert len(world.objects) == 4
    per_object = {}
    for inter in cfg.interactions:
        per_object.setdefault(inter.object, []).append(inter.name)
    assert sorted(len(v) for v in per_object.values()) == [2, 2, 2, 2]


@pytest.mark.parametrize("label", [1, 5, 7])
def test_three_finger_grasps_leave_ring_and_little_free(world, label):
    for seed in range(8):
        demo, failure, _ = demonstrate(world, label, seed, "zero")
        if demo is not None:
            break
    assert demo is not None, failure
    force = np.linalg.norm(demo.arrays["tactile"][-1].reshape(5, 3), axis=1) / 1000.0
    assert force[3] < 0.05 and force[4] < 0.05
    assert (force[:3] > 0.15).all()
    assert demo.arrays["object_pose"].shape == (len(demo), 28)
