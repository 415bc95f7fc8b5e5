"""What the demonstrator's own random draws leave unknowable in the whole-trajectory Delta_a^p.

The scripted demonstrator (``sim.demonstrator.plan_demo``) draws, besides the start, the grasp
and the hand's closure, two things that nothing a model is given (touch, start state, object
pose) can tell: the phase durations (transit, approach, closing, hold) and the transit's
sideways bump (up to ``scene.path_bump`` in a random direction, peaking mid-transit). This script
re-plans every demo of a recorded dataset from its seed (the same draws, bit for bit: no physics
is run, the planned flange path is FK of the planned joints), once as recorded and once with
``path_bump=0`` (the same random stream: the bump's draws are still made, then scaled by 0), and
measures per demo, over the T phase steps of the model (position RMS, cm, as eq. (12) over the
whole trajectory):

* ``bump``: the path without the bump against the path with it, the same timing (where the
  bump decided whether the Cartesian transit was reachable, one of the two fell back to the
  joint-space transit: that difference counts here too, as the bump's doing);
* ``timing``: the demo's own path re-timed to the dataset's mean phase boundaries (each segment,
  transit, approach, the rest, stretched linearly in phase) against itself;
* ``both``: the path without the bump, re-timed, against the demo as planned: what a model that
  knew the start, the grasp and the whole path exactly but neither draw would still miss.

Demos whose plan without the bump accepted another start draw (a collision check with the bump
decided otherwise) are left out and counted.

    python scripts/demonstrator_floor.py /work/data-cache/hardness-train-7adb2e3ac4
    python scripts/demonstrator_floor.py TRAIN_DIR --json train.json
    python scripts/demonstrator_floor.py TEST_DIR --reference train.json   # the train timing
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def resample(path: np.ndarray, phase: np.ndarray) -> np.ndarray:
    """``path`` (L, c) read at phases in [0, 1] (linear interpolation between steps)."""
    u = phase * (len(path) - 1)
    lo = np.minimum(np.floor(u).astype(int), len(path) - 2)
    frac = (u - lo)[:, None]
    return path[lo] * (1 - frac) + path[lo + 1] * frac


def retime(own: np.ndarray, mean: np.ndarray, phase: np.ndarray) -> np.ndarray:
    """Own phases of the steps ``phase`` when segment k of the mean boundaries ``mean`` is
    stretched onto segment k of the demo's own boundaries ``own`` (both increasing, 0 .. 1)."""
    k = np.clip(np.searchsorted(mean, phase, side="right") - 1, 0, len(mean) - 2)
    share = (phase - mean[k]) / (mean[k + 1] - mean[k])
    return own[k] + share * (own[k + 1] - own[k])


def plan_paths(scene, label: int, seed: int, nominal: dict):
    """(flange positions with the bump (L, 3), without (L, 3), arm boundaries (4,) in steps,
    same start draw) of one demo, planned twice from its seed."""
    import torch

    from sim.demonstrator import plan_demo
    from sim.kinematics import forward_kinematics
    from sim.scenes import World
    out = []
    for bump in (scene.path_bump, 0.0):
        world = World.build(dataclasses.replace(scene, path_bump=bump))
        world.extra["nominal_pre_grasp"] = nominal
        try:
            world.reset()
            plan = plan_demo(world, label, np.random.default_rng(seed))
        finally:
            world.close()
        pos = forward_kinematics(torch.as_tensor(plan.arm_q)).numpy()[:, :3]
        n_t, n_a, _, _ = plan.variation["phases"]
        bounds = np.array([0, n_t, n_t + n_a, len(plan.arm_q) - 1], dtype=float)
        out.append((pos, bounds, plan.variation["attempts"]))
    (with_bump, bounds, a1), (without, bounds0, a0) = out
    same = a1 == a0 and np.array_equal(bounds, bounds0)
    return with_bump, without, bounds, same


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", help="a recorded dataset directory (meta.json, demos/)")
    ap.add_argument("--limit", type=int, default=None, help="the first N demos only")
    ap.add_argument("--steps", type=int, default=200, help="the model's phase steps T")
    ap.add_argument("--reference", default=None,
                    help="take the mean phase boundaries from this dataset's demos (e.g. the "
                         "train split when scoring a test split), or from the --json output "
                         "of a run on it; default: the dataset's own")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    import torch
    torch.set_num_threads(1)
    path = Path(args.dataset)
    planned, skipped = plan_dataset(path, args.limit)
    if args.reference is None:
        mean_bounds = np.mean([b for _, _, b in planned], axis=0)
    elif args.reference.endswith(".json"):
        mean_bounds = np.array(json.loads(Path(args.reference).read_text())["mean_boundaries"])
    else:
        mean_bounds = np.mean([b for _, _, b in plan_dataset(Path(args.reference), None)[0]],
                              axis=0)
    phase = np.linspace(0.0, 1.0, args.steps)
    rows = {"bump": [], "timing": [], "both": []}
    for with_bump, without, own in planned:
        truth = resample(with_bump, phase)
        shifted = retime(own, mean_bounds, phase)
        rms = lambda a: float(np.sqrt(((a - truth) ** 2).sum(-1).mean()) * 100)  # noqa: E731
        rows["bump"].append(rms(resample(without, phase)))
        rows["timing"].append(rms(resample(with_bump, shifted)))
        rows["both"].append(rms(resample(without, shifted)))
    out = {"dataset": str(path), "reference": args.reference, "demos": len(planned),
           "skipped": skipped, "steps": args.steps, "mean_boundaries": mean_bounds.tolist()}
    for key, vals in rows.items():
        v = np.array(vals)
        out[key] = {"mean_cm": float(v.mean()), "sd_cm": float(v.std()),
                    "median_cm": float(np.median(v)), "max_cm": float(v.max())}
        print(f"{key:7s} {v.mean():.2f} +- {v.std():.2f} cm (median {np.median(v):.2f}, "
              f"max {v.max():.2f}) over {len(v)} demos")
    if skipped:
        print(f"left out: {skipped} demo(s) whose plan without the bump drew another start")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return out


def plan_dataset(path: Path, limit: int | None) -> tuple[list, int]:
    """Every demo of a dataset re-planned with and without the bump: [(with (L, 3), without
    (L, 3), arm boundaries in phase (4,))] and how many were left out."""
    from sim import placement
    from sim.config import SceneConfig
    from sim.demonstrator import nominal_pre_grasp_joints
    from sim.scenes import World
    from tacpromp_torch.data import load_dataset
    meta = json.loads((path / "meta.json").read_text())
    base = SceneConfig.coerce(meta["info"]["scene_config"])
    ds = load_dataset(path)
    demos = ds.demos[:limit] if limit else ds.demos
    nominal: dict = {}
    world = World.build(base)
    try:
        for label in sorted({int(d.label) for d in demos}):
            nominal[label] = nominal_pre_grasp_joints(world, label)
    finally:
        world.close()
    planned, skipped = [], 0
    for i, d in enumerate(demos):
        scene = base
        if base.moved:                  # the demo's true placement, as it was recorded
            poses = {name: d.arrays[placement.truth_array(name)][0]
                     for name in (o.name for o in base.objects)
                     if placement.truth_array(name) in d.arrays}
            scene = placement.placed_scene(base, poses)
        with_bump, without, bounds, same = plan_paths(scene, int(d.label), int(d.seed), nominal)
        if not np.allclose(with_bump[0], d.arrays["arm_pose"][0, :3], atol=0.02):
            raise SystemExit(f"demo {i}: the re-planned start is not the recorded one (another "
                             f"world version?)")
        if not same:
            skipped += 1
            continue
        planned.append((with_bump, without, bounds / bounds[-1]))
        print(f"\rplanned {i + 1}/{len(demos)}", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    return planned, skipped


if __name__ == "__main__":
    main()
