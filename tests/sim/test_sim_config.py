"""sim.config: the typed scene config names a wrong key or type; conf/scene composes to it."""
import copy
import json
from pathlib import Path

import pytest

from sim.config import SceneConfig

SCENES = ("hardness", "multi_object")


@pytest.mark.parametrize("name", SCENES)
def test_scene_files_give_a_config_that_round_trips(scene_dict, name):
    d = scene_dict(name)
    scene = SceneConfig.from_dict(d)
    assert scene.name == name and scene.physics.rate_hz == 480.0
    assert SceneConfig.from_dict(scene.to_dict()) == scene
    assert SceneConfig.coerce(scene) is scene
    json.dumps(scene.to_dict())                       # plain values only


def test_the_shared_base_gives_both_scenes_the_same_settings(scene_dict):
    """conf/scene/base.yaml holds what the scene files share; each scene only adds its own."""
    a, b = (scene_dict(n) for n in SCENES)
    for key in ("physics", "hand", "table", "initial_pose", "timing", "path_bump", "n_test"):
        assert a[key] == b[key]
    assert a["success"]["max_displacement"] != b["success"]["max_displacement"]
    text = (Path(__file__).resolve().parents[2] / "conf/scene/hardness.yaml").read_text()
    assert "physics:" not in text and "initial_pose:" not in text


def test_defaults_fill_keys_left_out(scene_dict):
    d = copy.deepcopy(scene_dict("hardness"))
    for key in ("solver_iterations", "gravity"):
        del d["physics"][key]
    del d["path_bump"]
    del d["interactions"][0]["along"]
    scene = SceneConfig.from_dict(d)
    assert scene.physics.solver_iterations == 50 and scene.physics.gravity == -9.81
    assert scene.path_bump == 0.0 and scene.interactions[0].along == (0.0, 0.0)


@pytest.mark.parametrize("edit, message", [
    (lambda d: d["hand"].update(max_torque="abc"),
     "scene.hand.max_torque: expected a number, got 'abc'"),
    (lambda d: d["hand"].update(max_torqe=0.3), "scene.hand.max_torqe: unknown key"),
    (lambda d: d["physics"].update(substeps=8.5), "scene.physics.substeps: expected an integer"),
    (lambda d: d["timing"].update(hold=[30]), "scene.timing.hold: expected 2 values, got 1"),
    (lambda d: d["objects"][0]["parts"][0].update(shape="cone"),
     r"scene.objects\[0\].parts\[0\]: unknown part shape 'cone'"),
    (lambda d: d["objects"][0].update(fixed="yes"), r"scene.objects\[0\].fixed: expected true"),
    (lambda d: d["interactions"][0].update(part="lid"), "has no part 'lid'"),
    (lambda d: d.pop("success"), "scene.success: missing"),
])
def test_a_wrong_key_or_type_names_the_key(scene_dict, edit, message):
    d = copy.deepcopy(scene_dict("hardness"))
    edit(d)
    with pytest.raises(ValueError, match=message):
        SceneConfig.from_dict(d)
