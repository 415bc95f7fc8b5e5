"""Record an experiment's demonstrations: ``python -m sim.record +exp=hardness``.

The dataset goes to ``data.root/<scene>-<split>-<key>`` (format: :mod:`tacpromp_torch.data`),
where ``key`` hashes everything the demonstrations depend on (the resolved scene config, the
seed, ``data.demos_per_interaction``, ``data.sensor_noise`` and the split), so a change of any of
these gives a fresh cache and an unchanged config reuses it.

- "train": ``data.demos_per_interaction`` demos of every interaction, in interaction order;
- "test": ``scene.n_test`` new demos, interactions drawn at random, seeds never used in train.

Each demonstration runs in one of ``data.workers`` processes (each its own PyBullet DIRECT
client). A failed grasp (object knocked over or displaced, a fingertip of the pattern without
contact, an unexpected finger in contact, no reachable start) is reported and replaced by a new
attempt with a new seed; the failures are counted in the dataset's ``info``.
"""
from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
import re
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

MAX_ATTEMPTS = 25
_SCENE, _NOMINAL = None, {}   # per worker process: the scene config, shared nominal IK


def _plain(cfg) -> dict:
    from omegaconf import OmegaConf
    if isinstance(cfg, dict):
        return cfg
    return OmegaConf.to_container(cfg, resolve=True)


def dataset_key(cfg, split: str) -> str:
    blob = {"scene": _plain(cfg.scene), "seed": int(cfg.seed),
            "demos_per_interaction": int(cfg.data.demos_per_interaction),
            "sensor_noise": str(cfg.data.sensor_noise), "split": split, "format": 1}
    return hashlib.sha1(json.dumps(blob, sort_keys=True).encode()).hexdigest()[:10]


def dataset_dir(cfg, split: str) -> Path:
    """``Path(cfg.data.root) / f"{cfg.scene.name}-{split}-{key}"``."""
    if split not in ("train", "test"):
        raise ValueError(f"split must be 'train' or 'test', not {split!r}")
    return Path(cfg.data.root) / f"{cfg.scene.name}-{split}-{dataset_key(cfg, split)}"


def demo_seed(seed: int, split: str, index: int, attempt: int) -> int:
    """A 31-bit seed for attempt ``attempt`` of demo ``index`` of ``split``."""
    tag = {"train": 1, "test": 2}[split]
    return int(np.random.SeedSequence([int(seed), tag, int(index), int(attempt)])
               .generate_state(1)[0] & 0x7FFFFFFF)


def jobs(cfg, split: str) -> list[tuple[int, int]]:
    """(index, label) of every demonstration of ``split``."""
    n_inter = len(cfg.scene.interactions)
    if split == "train":
        k = int(cfg.data.demos_per_interaction)
        return [(i, i // k) for i in range(n_inter * k)]
    rng = np.random.default_rng([int(cfg.seed), 2])
    return [(i, int(l)) for i, l in enumerate(rng.integers(0, n_inter, int(cfg.scene.n_test)))]


def _init_worker(scene_cfg: dict) -> None:
    global _SCENE, _NOMINAL
    import torch
    torch.set_num_threads(1)
    _SCENE, _NOMINAL = scene_cfg, {}


def _run_job(args) -> dict:
    index, label, seed, split, noise = args
    from .demonstrator import demonstrate
    from .scenes import World
    failures = []
    for attempt in range(MAX_ATTEMPTS):
        s = demo_seed(seed, split, index, attempt)
        # A fresh world for every attempt (0.1 s): restoreState leaves solver state behind, and
        # grasps are chaotic enough that a client's history changed some demos (29 of 160
        # multi_object demos differed between two runs with 2 workers). The nominal pre-grasp
        # IK (a function of the scene alone) is shared between the worlds of one worker.
        world = World.build(_SCENE)
        world.extra["nominal_pre_grasp"] = _NOMINAL
        try:
            demo, failure, _ = demonstrate(world, label, s, noise)
        finally:
            world.close()
        if demo is not None:
            return {"index": index, "label": label, "seed": s, "arrays": demo.arrays,
                    "failures": failures}
        failures.append(failure)
    raise RuntimeError(f"demo {index} (interaction {label}) failed {MAX_ATTEMPTS} times: "
                       f"{Counter(failures).most_common(3)}")


def _reason(failure: str) -> str:
    """A failure message without its numbers: 'mug displaced by 3.2 cm' -> 'mug displaced'."""
    f = failure.split(" (")[0].split(":")[0]
    f = re.sub(r" by [0-9.]+ cm$", "", f)
    return re.sub(r" at step \d+$", "", f)


def generate(cfg, split: str, progress: bool = True) -> tuple[list, dict]:
    """Simulate the demonstrations of ``split``; returns (demos, info)."""
    from tqdm import tqdm

    from tacpromp_torch.data import Demonstration

    scene = _plain(cfg.scene)
    todo = [(i, l, int(cfg.seed), split, str(cfg.data.sensor_noise)) for i, l in jobs(cfg, split)]
    workers = max(1, min(int(cfg.data.workers), len(todo)))
    t0 = time.perf_counter()
    results = []
    bar = tqdm(total=len(todo), desc=f"{scene['name']} {split}", disable=not progress,
               unit="demo")
    if workers == 1:
        _init_worker(scene)
        for job in todo:
            results.append(_run_job(job))
            bar.update()
    else:
        method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
        with mp.get_context(method).Pool(workers, _init_worker, (scene,)) as pool:
            for r in pool.imap_unordered(_run_job, todo):
                results.append(r)
                bar.update()
                n_fail = sum(len(x["failures"]) for x in results)
                bar.set_postfix(failed=n_fail)
    bar.close()
    results.sort(key=lambda r: r["index"])
    failures = [f for r in results for f in r["failures"]]
    reasons = Counter(_reason(f) for f in failures)
    attempts = len(results) + len(failures)
    info = {"generator": "sim.record", "scene": scene["name"], "split": split,
            "interactions": [x["name"] for x in scene["interactions"]],
            "seed": int(cfg.seed), "sensor_noise": str(cfg.data.sensor_noise),
            "demos_per_interaction": int(cfg.data.demos_per_interaction),
            "failed_grasps": len(failures), "attempts": attempts,
            "failed_share": len(failures) / attempts, "failure_reasons": dict(reasons),
            "seconds": round(time.perf_counter() - t0, 2), "workers": workers,
            "hand": "actuator commands (glove mapping); hand_measured: measured actuator angles",
            "scene_config": scene}
    demos = [Demonstration(r["arrays"], label=r["label"], seed=r["seed"]) for r in results]
    return demos, info


def ensure_dataset(cfg, split: str = "train", progress: bool = True) -> Path:
    """The dataset directory of ``split``, simulated first if it is not there yet."""
    from tacpromp_torch.data import save_dataset

    path = dataset_dir(cfg, split)
    if (path / "meta.json").is_file():
        return path
    demos, info = generate(cfg, split, progress)
    save_dataset(path, demos, info)
    print(f"{split}: {len(demos)} demonstrations in {info['seconds']:.1f} s; "
          f"{info['failed_grasps']} of {info['attempts']} scripted grasps failed and were "
          f"replaced ({100 * info['failed_share']:.1f} %) {info['failure_reasons'] or ''}")
    print(f"wrote {path.resolve()}")
    return path


def _main(cfg) -> None:
    from omegaconf import OmegaConf
    print(OmegaConf.to_yaml({"seed": cfg.seed, "data": cfg.data, "scene": cfg.scene}))
    for split in ("train", "test"):
        ensure_dataset(cfg, split)


try:
    import hydra

    @hydra.main(version_base="1.3", config_path="../conf", config_name="config")
    def main(cfg) -> None:
        _main(cfg)
except ImportError:  # pragma: no cover
    def main() -> None:
        sys.exit("sim.record needs hydra-core")


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    main()
