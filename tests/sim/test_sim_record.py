"""sim.record: seeds, job lists, and datasets that do not depend on the number of workers."""
import numpy as np
import pytest

pytest.importorskip("pybullet")

from sim.record import demo_seed, generate, jobs


def test_train_and_test_seeds_never_meet(scene_config):
    scene = scene_config("hardness")
    kw = dict(seed=0, demos_per_interaction=20)
    train = {demo_seed(0, "train", i, a) for i, _ in jobs(scene, "train", **kw) for a in range(5)}
    test = {demo_seed(0, "test", i, a) for i, _ in jobs(scene, "test", **kw) for a in range(5)}
    assert not train & test
    labels = [l for _, l in jobs(scene, "train", **kw)]
    assert labels == sorted(labels) and np.bincount(labels).tolist() == [20, 20, 20]
    assert len(jobs(scene, "test", **kw)) == scene.n_test
    with pytest.raises(ValueError, match="split"):
        jobs(scene, "val", **kw)


@pytest.mark.parametrize("name, n_demos", [
    ("hardness", 6),
    # multi_object's attempts fail more often (planning, knock-overs): the failures counted
    # are compared too; about a minute more, so in the slow run
    pytest.param("multi_object", 16, marks=pytest.mark.slow),
])
def test_datasets_do_not_depend_on_the_number_of_workers(scene_dict, name, n_demos):
    """Each attempt runs in a fresh world and the IK warm starts are computed once, before the
    demos: which worker ran what before cannot change a demo, nor the failures counted."""
    scene = scene_dict(name)
    runs = [generate(scene, "train", seed=0, demos_per_interaction=2, workers=workers,
                     progress=False) for workers in (2, 1)]
    (a, info_a), (b, info_b) = runs
    assert len(a) == len(b) == n_demos and info_a["workers"] == 2 and info_b["workers"] == 1
    for x, y in zip(a, b):
        assert x.seed == y.seed and x.label == y.label and sorted(x.arrays) == sorted(y.arrays)
        for key in x.arrays:
            np.testing.assert_array_equal(x.arrays[key], y.arrays[key])
    assert {k: v for k, v in info_a.items() if k not in ("seconds", "workers")} == \
        {k: v for k, v in info_b.items() if k not in ("seconds", "workers")}
