"""Datasets: the cache key of simulated ones, recording once, and a user's own datasets."""
from __future__ import annotations

import numpy as np
import pytest

from tacpromp_app.datasets import dataset_dir, ensure_dataset
from tacpromp_app.train import train
from tacpromp_torch import Demonstration, load_dataset, save_dataset


def _cfg(compose_cfg, tmp_path, **data):
    """The hardness experiment recording zero-noise data under ``tmp_path`` with one worker."""
    d = {"root": str(tmp_path), "demos_per_interaction": 2, "workers": 1, "sensor_noise": "zero",
         **data}
    return compose_cfg("+exp=hardness", "progress_bar=false",
                       *(f"data.{k}={v}" for k, v in d.items()))


def test_dataset_dir_changes_with_everything_the_demos_depend_on(tmp_path, compose_cfg):
    base = _cfg(compose_cfg, tmp_path)
    d0 = dataset_dir(base, "train")
    assert d0.parent == tmp_path and d0.name.startswith("hardness-train-")
    assert dataset_dir(base, "test") != d0
    assert dataset_dir(_cfg(compose_cfg, tmp_path, demos_per_interaction=3), "train") != d0
    assert dataset_dir(_cfg(compose_cfg, tmp_path, sensor_noise="default"), "train") != d0
    other = _cfg(compose_cfg, tmp_path)
    other.seed = 1
    assert dataset_dir(other, "train") != d0
    other = _cfg(compose_cfg, tmp_path)
    other.scene.hand.max_torque = 0.4
    assert dataset_dir(other, "train") != d0
    assert dataset_dir(_cfg(compose_cfg, tmp_path), "train") == d0
    with pytest.raises(ValueError):
        dataset_dir(base, "val")


def test_a_new_world_version_records_afresh(compose_cfg, monkeypatch):
    import sim
    cfg = compose_cfg("+exp=hardness")
    before = dataset_dir(cfg, "train").name
    monkeypatch.setattr(sim, "WORLD_VERSION", sim.WORLD_VERSION + 1)
    assert dataset_dir(cfg, "train").name != before


@pytest.mark.slow
def test_ensure_dataset_writes_a_loadable_dataset_once(tmp_path, capsys, compose_cfg):
    cfg = _cfg(compose_cfg, tmp_path, demos_per_interaction=1)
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


def test_dataset_whose_channels_do_not_match_the_layout(tmp_path, make_cfg):
    demos = [Demonstration({"tactile": np.zeros((20, 12)), "hand": np.zeros((20, 5)),
                            "arm_pose": np.tile([0.5, 0, 0.5, 1, 0, 0, 0], (20, 1))}, 0, 0)]
    save_dataset(tmp_path / "ds", demos * 3)
    with pytest.raises(ValueError, match="tactile"):
        train(make_cfg(tmp_path, f"data.path={tmp_path / 'ds'}"))


def test_corrupt_dataset_is_reported(tmp_path):
    demos = [Demonstration({"tactile": np.zeros((5, 15))}, 0, 0)] * 2
    path = save_dataset(tmp_path / "ds", demos)
    (path / "meta.json").write_text("{not json")
    with pytest.raises(ValueError, match="corrupt"):
        load_dataset(path)
    path = save_dataset(tmp_path / "ds2", demos)
    (path / "demos" / "00001.npz").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="corrupt"):
        load_dataset(path)


def test_saving_a_dataset_never_leaves_half_a_dataset(tmp_path):
    good = [Demonstration({"tactile": np.zeros((5, 15))}, 0, 0)] * 2
    path = save_dataset(tmp_path / "ds", good)
    bad = good + [Demonstration({"tactile": np.full((5, 15), np.nan)}, 0, 0)]
    with pytest.raises(ValueError, match="NaN"):
        save_dataset(path, bad)
    assert len(load_dataset(path)) == 2            # the old dataset is intact
    assert [p.name for p in tmp_path.iterdir()] == ["ds"]   # no temporary left behind
