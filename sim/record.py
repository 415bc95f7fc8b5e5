"""Record the scripted demonstrations of a scene: :func:`generate`.

- "train": ``demos_per_interaction`` demos of every interaction, in interaction order;
- "test": ``scene.n_test`` new demos, interactions drawn at random, seeds never used in train.

Each demonstration runs in one of ``workers`` processes (each its own PyBullet DIRECT client).
A failed grasp (object knocked over or displaced, a fingertip of the pattern without contact,
an unexpected finger in contact, no reachable start) is reported and replaced by a new attempt
with a new seed; the failures are counted in the returned ``info``.

With ``scene.placement`` (every split) or ``scene.test_placement`` (the test split), every
attempt first draws where the objects stand (:mod:`sim.placement`, from its own random stream,
so the demonstrator's draws are those of the fixed scene) and records in the demo, per object,
the true planar pose (``placement_<object>``) and the pose as motion capture measured it
(``context_<object>``): (T, 3) arrays, x [m], y [m], yaw [rad], the same row at every step.
``info["context"]`` names them. A fixed scene records exactly what it recorded before.
"""
from __future__ import annotations

import dataclasses
import math
import multiprocessing as mp
import re
import time
from collections import Counter

import numpy as np

from tacpromp_torch.data import Demonstration

from .config import SceneConfig

MAX_ATTEMPTS = 25
SPLITS = ("train", "test")
_SCENE, _NOMINAL = None, {}   # per worker process: the scene config, shared nominal IK


def demo_seed(seed: int, split: str, index: int, attempt: int) -> int:
    """A 31-bit seed for attempt ``attempt`` of demo ``index`` of ``split``."""
    tag = {"train": 1, "test": 2}[split]
    return int(np.random.SeedSequence([int(seed), tag, int(index), int(attempt)])
               .generate_state(1)[0] & 0x7FFFFFFF)


def jobs(scene: SceneConfig | dict, split: str, *, seed: int, demos_per_interaction: int
         ) -> list[tuple[int, int]]:
    """(index, label) of every demonstration of ``split``."""
    if split not in SPLITS:
        raise ValueError(f"split must be 'train' or 'test', not {split!r}")
    scene = SceneConfig.coerce(scene)
    n_inter = len(scene.interactions)
    if split == "train":
        k = int(demos_per_interaction)
        return [(i, i // k) for i in range(n_inter * k)]
    rng = np.random.default_rng([int(seed), 2])
    return [(i, int(l)) for i, l in enumerate(rng.integers(0, n_inter, scene.n_test))]


def _init_worker(scene: SceneConfig) -> None:
    global _SCENE, _NOMINAL
    import torch
    torch.set_num_threads(1)
    _SCENE, _NOMINAL = scene, {}


def _nominal_job(label: int) -> tuple[int, np.ndarray]:
    """The IK warm start of interaction ``label``'s pre-grasp (a function of the scene alone),
    computed on the nominal scene's world."""
    from .demonstrator import nominal_pre_grasp_joints
    from .scenes import World
    world = World.build(_SCENE)
    try:
        return label, nominal_pre_grasp_joints(world, label)
    finally:
        world.close()


def _run_job(args) -> dict:
    index, label, seed, split, noise, *nominal = args
    from . import placement
    from .demonstrator import demonstrate
    from .scenes import World
    _NOMINAL.update(*nominal)
    if label not in _NOMINAL:
        _NOMINAL.update([_nominal_job(label)])
    failures = []
    for attempt in range(MAX_ATTEMPTS):
        s = demo_seed(seed, split, index, attempt)
        scene, poses = _SCENE, None
        if _SCENE.moved:
            # the placement (own random streams, so the demonstrator's draws stay as they are):
            # the split's offsets, or the nominal poses in a split without placement
            cfg = _SCENE.split_placement(split)
            poses = (placement.draw(_SCENE, cfg, np.random.default_rng([s, 3])) if cfg
                     else placement.nominal(_SCENE))
            scene = placement.placed_scene(_SCENE, poses)
        # A fresh world for every attempt (0.1 s): restoreState leaves solver state behind, and
        # grasps are chaotic enough that a client's history would change the demo. The nominal
        # pre-grasp IK (a function of the scene alone, from the nominal scene when the objects
        # move) is computed once per interaction before the demos and shared by every world.
        world = World.build(scene)
        world.extra["nominal_pre_grasp"] = _NOMINAL
        try:
            demo, failure, _ = demonstrate(world, label, s, noise)
        finally:
            world.close()
        if demo is not None:
            arrays = demo.arrays
            if poses is not None:       # the true and the measured placement, (T, 3) rows
                measured = placement.measure(_SCENE, poses, np.random.default_rng([s, 4]))
                T = len(arrays["tactile"])
                for name in poses:
                    arrays[placement.truth_array(name)] = np.tile(poses[name], (T, 1))
                    arrays[placement.context_array(name)] = np.tile(measured[name], (T, 1))
            return {"index": index, "label": label, "seed": s, "arrays": arrays,
                    "failures": failures}
        failures.append(failure)
    raise RuntimeError(f"demo {index} (interaction {label}) failed {MAX_ATTEMPTS} times: "
                       f"{Counter(failures).most_common(3)}")


def _reason(failure: str) -> str:
    """A failure message without its numbers: 'mug displaced by 3.2 cm' -> 'mug displaced'."""
    f = failure.split(" (")[0].split(":")[0]
    f = re.sub(r" by [0-9.]+ cm$", "", f)
    return re.sub(r" at step \d+$", "", f)


def generate(scene: SceneConfig | dict, split: str, *, seed: int, demos_per_interaction: int,
             sensor_noise: str = "default", workers: int = 1, progress: bool = True
             ) -> tuple[list[Demonstration], dict]:
    """Simulate the demonstrations of ``split`` of ``scene``; returns (demos, info).

    The same arguments give the same demos, bit for bit, whatever ``workers``. ``info`` holds
    the failed attempts (count, share, reasons), the wall time and the scene config.
    """
    from tqdm import tqdm

    scene = SceneConfig.coerce(scene)
    todo = jobs(scene, split, seed=seed, demos_per_interaction=demos_per_interaction)
    labels = sorted({l for _, l in todo})
    workers = max(1, min(int(workers), len(todo)))
    t0 = time.perf_counter()
    results = []
    bar = tqdm(total=len(todo), desc=f"{scene.name} {split}", disable=not progress, unit="demo")

    def run(i, l, nominal):
        return (i, l, int(seed), split, str(sensor_noise), nominal)
    if workers == 1:
        _init_worker(scene)
        nominal = dict(map(_nominal_job, labels))
        for i, l in todo:
            results.append(_run_job(run(i, l, nominal)))
            bar.update()
    else:
        method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
        with mp.get_context(method).Pool(workers, _init_worker, (scene,)) as pool:
            nominal = dict(pool.map(_nominal_job, labels, chunksize=1))
            for r in pool.imap_unordered(_run_job, [run(i, l, nominal) for i, l in todo]):
                results.append(r)
                bar.update()
                bar.set_postfix(failed=sum(len(x["failures"]) for x in results))
    bar.close()
    results.sort(key=lambda r: r["index"])
    failures = [f for r in results for f in r["failures"]]
    attempts = len(results) + len(failures)
    info = {"generator": "sim.record", "scene": scene.name, "split": split,
            "interactions": [x.name for x in scene.interactions],
            "seed": int(seed), "sensor_noise": str(sensor_noise),
            "demos_per_interaction": int(demos_per_interaction),
            "failed_grasps": len(failures), "attempts": attempts,
            "failed_share": len(failures) / attempts,
            "failure_reasons": dict(Counter(_reason(f) for f in failures)),
            "seconds": round(time.perf_counter() - t0, 2), "workers": workers,
            "hand": "actuator commands (glove mapping); hand_measured: measured actuator angles",
            "scene_config": scene.to_dict()}
    if scene.moved:
        from .placement import context_array, truth_array
        info["context"] = {
            "groups": {o.name: context_array(o.name) for o in scene.objects},
            "truth": {o.name: truth_array(o.name) for o in scene.objects},
            "layout": "(T, 3) per object, the same row at every step: planar pose of the "
                      "object's bottom centre, x [m], y [m], yaw [rad], world frame",
            "measured": "motion capture: truth + N(0, sd^2)",
            "noise_sd": {"x_m": scene.mocap.position, "y_m": scene.mocap.position,
                         "yaw_rad": math.radians(scene.mocap.yaw_deg)},
            "placement": (dataclasses.asdict(scene.split_placement(split))
                          if scene.split_placement(split) else None)}
    demos = [Demonstration(r["arrays"], label=r["label"], seed=r["seed"]) for r in results]
    return demos, info
