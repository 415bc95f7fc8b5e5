"""The experiment's datasets: simulated ones recorded once and cached, or a user's own.

A simulated dataset goes to ``data.root/<scene>-<split>-<key>`` (format: :mod:`tacpromp_torch.data`),
where ``key`` hashes everything the demonstrations depend on (the resolved scene config, the
seed, ``data.demos_per_interaction``, ``data.sensor_noise``, the split and
``sim.WORLD_VERSION``), so a change of any of
these gives a fresh cache and an unchanged config reuses it.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from tacpromp_torch import load_dataset, save_dataset
from tacpromp_torch.data import DemoDataset

from .config import scene_config

SPLITS = ("train", "test")


def dataset_key(cfg: DictConfig, split: str) -> str:
    from sim import WORLD_VERSION
    scene = OmegaConf.to_container(cfg.scene, resolve=True)
    if scene.get("placement") is None and scene.get("test_placement") is None:
        for key in ("placement", "test_placement", "mocap"):   # a fixed scene: what it recorded
            scene.pop(key, None)                               # before these keys, same key
    elif split == "train" and scene.get("placement") is not None:
        scene.pop("test_placement", None)       # the train demos do not depend on it
    blob = {"scene": scene, "seed": int(cfg.seed),
            "demos_per_interaction": int(cfg.data.demos_per_interaction),
            "sensor_noise": str(cfg.data.sensor_noise), "split": split, "format": 1,
            "world": WORLD_VERSION}
    return hashlib.sha1(json.dumps(blob, sort_keys=True).encode()).hexdigest()[:10]


def dataset_dir(cfg: DictConfig, split: str) -> Path:
    """``data.root / f"{scene.name}-{split}-{key}"``."""
    if split not in SPLITS:
        raise ValueError(f"split must be 'train' or 'test', not {split!r}")
    return Path(cfg.data.root) / f"{cfg.scene.name}-{split}-{dataset_key(cfg, split)}"


def ensure_dataset(cfg: DictConfig, split: str = "train", progress: bool = True,
                   log=print) -> Path:
    """The dataset directory of ``split``, simulated first if it is not there yet (what the
    simulation did goes to ``log``)."""
    path = dataset_dir(cfg, split)
    if (path / "meta.json").is_file():
        return path
    from sim.record import generate      # PyBullet is loaded only when something is simulated
    demos, info = generate(scene_config(cfg), split, seed=int(cfg.seed),
                           demos_per_interaction=int(cfg.data.demos_per_interaction),
                           sensor_noise=str(cfg.data.sensor_noise),
                           workers=int(cfg.data.workers), progress=progress)
    save_dataset(path, demos, info)
    log(f"{split}: simulated {len(demos)} demonstrations in {info['seconds']:.1f} s; "
        f"{info['failed_grasps']} of {info['attempts']} scripted grasps failed and were "
        f"replaced ({100 * info['failed_share']:.1f} %) {info['failure_reasons'] or ''}")
    log(f"wrote {path.resolve()}")
    return path


def dataset_path(cfg: DictConfig, split: str, log=print) -> Path | None:
    """The user's dataset of ``split`` (``data.path`` / ``data.test_path``), else the simulated
    one; with ``data.path`` and no ``data.test_path`` there is no test split (None): nothing is
    simulated for a user's own data."""
    user = cfg.data.path if split == "train" else cfg.data.test_path
    if user:
        return Path(user)
    if split == "test" and cfg.data.path:
        return None
    return ensure_dataset(cfg, split, progress=bool(cfg.progress_bar), log=log)


def sources(arm: str, hand: str = "hand") -> dict[str, str]:
    """The dataset arrays of the model's arm and hand groups: arm pose or joints."""
    return {"arm": "arm_pose" if arm == "pose" else "arm_joints", "hand": hand}


def read_demos(path: str | Path, layout, arm: str, hand: str = "hand"
               ) -> tuple[DemoDataset, list]:
    """(dataset, trajectories in ``layout`` order) of the dataset directory ``path``. Whatever
    is wrong with its files (malformed meta.json, arrays of the wrong kind or shape) raises one
    ValueError naming the dataset; a missing directory raises FileNotFoundError."""
    try:
        ds = load_dataset(path)
        return ds, ds.trajectories(dict(layout), sources(arm, hand))
    except (FileNotFoundError, ValueError) as e:
        raise type(e)(f"{e}" if str(path) in str(e) else f"dataset {path}: {e}") from None
    except (OSError, TypeError, AttributeError, KeyError, IndexError, EOFError) as e:
        raise ValueError(f"dataset {path} cannot be read: {type(e).__name__}: {e}") from None


def check_user_datasets(cfg: DictConfig) -> None:
    """A user's ``data.path`` / ``data.test_path`` exist as dataset directories (checked before
    any work, so a typo fails in a second, not after the LOOCV and the fits)."""
    for key in ("path", "test_path"):
        path = cfg.data[key]
        if path and not (Path(path) / "meta.json").is_file():
            what = "no dataset directory" if not Path(path).is_dir() else \
                "not a tacpromp dataset (no meta.json)"
            raise FileNotFoundError(f"data.{key}={path}: {what} at {path}")


def load_demos(cfg: DictConfig, split: str, layout, log=print
               ) -> tuple[DemoDataset, list, Path] | tuple[None, None, None]:
    """(dataset, trajectories in ``layout`` order, path) of ``split``; Nones where there is no
    such split (:func:`dataset_path`)."""
    path = dataset_path(cfg, split, log)
    if path is None:
        return None, None, None
    return (*read_demos(path, layout, cfg.data.arm), path)
