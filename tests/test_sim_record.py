"""sim.record: cache keys, seeds, and (slow) a whole small dataset through the loader."""
import numpy as np
import pytest
from omegaconf import OmegaConf

pytest.importorskip("pybullet")

from sim.record import dataset_dir, demo_seed, jobs


def _cfg(tmp_path, **data):
    scene = OmegaConf.load("conf/scene/hardness.yaml")
    d = {"root": str(tmp_path), "demos_per_interaction": 2, "workers": 1, "sensor_noise": "zero"}
    d.update(data)
    return OmegaConf.create({"seed": 0, "data": d, "scene": scene})


def test_dataset_dir_changes_with_everything_the_demos_depend_on(tmp_path):
    base = _cfg(tmp_path)
    d0 = dataset_dir(base, "train")
    assert d0.parent == tmp_path and d0.name.startswith("hardness-train-")
    assert dataset_dir(base, "test") != d0
    assert dataset_dir(_cfg(tmp_path, demos_per_interaction=3), "train") != d0
    assert dataset_dir(_cfg(tmp_path, sensor_noise="default"), "train") != d0
    other = _cfg(tmp_path)
    other.seed = 1
    assert dataset_dir(other, "train") != d0
    other = _cfg(tmp_path)
    other.scene.hand.max_torque = 0.4
    assert dataset_dir(other, "train") != d0
    assert dataset_dir(_cfg(tmp_path), "train") == d0
    with pytest.raises(ValueError):
        dataset_dir(base, "val")


def test_train_and_test_seeds_never_meet(tmp_path):
    cfg = _cfg(tmp_path, demos_per_interaction=20)
    train = {demo_seed(0, "train", i, a) for i, _ in jobs(cfg, "train") for a in range(5)}
    test = {demo_seed(0, "test", i, a) for i, _ in jobs(cfg, "test") for a in range(5)}
    assert not train & test
    labels = [l for _, l in jobs(cfg, "train")]
    assert labels == sorted(labels) and np.bincount(labels).tolist() == [20, 20, 20]
    assert len(jobs(cfg, "test")) == cfg.scene.n_test


@pytest.mark.slow
def test_ensure_dataset_writes_a_loadable_dataset_once(tmp_path, capsys):
    from sim.record import ensure_dataset
    from tacpromp_torch.data import load_dataset
    cfg = _cfg(tmp_path, demos_per_interaction=1)
    path = ensure_dataset(cfg, "train", progress=False)
    ds = load_dataset(path)
    assert len(ds) == 3 and ds.labels.tolist() == [0, 1, 2]
    assert "failed_grasps" in ds.meta["info"]
    assert "wrote" in capsys.readouterr().out
    mtime = (path / "meta.json").stat().st_mtime
    assert ensure_dataset(cfg, "train", progress=False) == path
    assert (path / "meta.json").stat().st_mtime == mtime
    traj = ds.trajectories({"tactile": 15, "hand": 5, "arm": 7})
    assert traj[0].shape[1] == 27


def test_datasets_do_not_depend_on_the_number_of_workers(tmp_path):
    """Each attempt runs in a fresh world: which worker ran what before cannot change a demo."""
    from hydra import compose, initialize_config_dir
    from sim.record import ensure_dataset
    from tacpromp_torch import load_dataset
    from pathlib import Path
    conf = str(Path(__file__).resolve().parents[1] / "conf")
    paths = []
    for workers in (2, 1):
        with initialize_config_dir(version_base="1.3", config_dir=conf):
            cfg = compose("config", overrides=[
                "+exp=multi_object", f"data.root={tmp_path / str(workers)}",
                "data.demos_per_interaction=2", "scene.n_test=1", f"data.workers={workers}"])
        paths.append(ensure_dataset(cfg, "train", progress=False))
    a, b = (load_dataset(p) for p in paths)
    for x, y in zip(a.demos, b.demos):
        assert x.seed == y.seed
        for key in ("tactile", "arm_joints", "hand"):
            np.testing.assert_array_equal(x.arrays[key], y.arrays[key])
