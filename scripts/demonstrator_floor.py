"""What the demonstrator's own random draws leave unknowable in the whole-trajectory Delta_a^p.

The scripted demonstrator (``sim.demonstrator.plan_demo``) draws, besides the start, the grasp
and the hand's closure, things that nothing a model is given (touch, start state, object pose)
can tell: the phase durations (transit, approach, closing, hold) and the transit's random bend.
A Cartesian transit (a straight line from the start to the pre-grasp, arced up by
``path_lift``) is bent sideways by up to ``scene.path_bump`` in a random direction, peaking
mid-transit; where that line leaves the reachable set the transit falls back to joint space
(minimum jerk from the start joints to the pre-grasp joints), bent by a random joint offset
(N(0, ``scene.joint_bump``^2) per joint, also peaking mid-transit). This script re-plans every
demo of a recorded dataset from its seed (the same draws, bit for bit: no physics is run, the
planned flange path is FK of the planned joints), once as recorded and once without the bends:
``path_bump=0`` (the same random stream: the bump's draws are still made, then scaled by 0),
and a transit that then goes through joint space has its joint bend taken out (minimum jerk
between the same start and end joints; not re-planned, as the collision checks might then
draw another start; ``--path-bump-only`` keeps the joint bend, the figure of the first version
of this script). It measures per demo, over the T phase steps of the model (position RMS, cm,
as eq. (12) over the whole trajectory):

* ``bump``: the path without the bends against the path with them, the same timing (where a
  bend decided whether the Cartesian transit was reachable, one of the two fell back to the
  joint-space transit: that difference counts here too, as the bend's doing);
* ``timing``: the demo's own path re-timed to the dataset's mean phase boundaries (each segment,
  transit, approach, the rest, stretched linearly in phase) against itself;
* ``both``: the path without the bends, re-timed, against the demo as planned: what a model that
  knew the start, the grasp and the whole path exactly but none of these draws would still miss.

It also counts the demos whose transit went through joint space (``joint_space``). Demos whose
plan without the bends accepted another start draw (a collision check with the bend decided
otherwise) are left out and counted.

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


def plan_paths(scene, label: int, seed: int, nominal: dict, joint_bend: bool = True):
    """(flange positions with the bends (L, 3), without (L, 3), arm boundaries (4,) in steps,
    same start draw) of one demo, planned twice from its seed; ``joint_bend=False``: only the
    Cartesian bump is taken away, the joint-space transit's bend is kept."""
    import torch

    from sim.demonstrator import min_jerk, plan_demo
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
        q = plan.arm_q.copy()
        n_t, n_a, _, _ = plan.variation["phases"]
        joint = joint_space_transit(q, n_t)
        if bump == 0.0 and joint and joint_bend:
            # the joint-space transit without its bend: the same start and end joints, minimum
            # jerk between them (not re-planned: without the bend the demonstrator's collision
            # check could have drawn another start)
            s = min_jerk(n_t)[:, None]
            q[1:n_t + 1] = q[0] + s * (q[n_t] - q[0])
        pos = forward_kinematics(torch.as_tensor(q)).numpy()[:, :3]
        bounds = np.array([0, n_t, n_t + n_a, len(q) - 1], dtype=float)
        out.append((pos, bounds, plan.variation["attempts"], joint))
    (with_bump, bounds, a1, joint), (without, bounds0, a0, _) = out
    same = a1 == a0 and np.array_equal(bounds, bounds0)
    return with_bump, without, bounds, same, joint


def joint_space_transit(arm_q: np.ndarray, n_transit: int, tol: float = 1e-9) -> bool:
    """Whether a plan's transit (joints ``arm_q[1:n_transit + 1]``) is the demonstrator's
    joint-space one: minimum jerk from the start joints to the transit's last ones plus
    sin(pi s) times one joint offset (clipping to the joint limits aside, a rank-one rest)."""
    from sim.demonstrator import min_jerk
    q0, qt = arm_q[0], arm_q[1:n_transit + 1]
    s = min_jerk(n_transit)[:, None]
    rest = qt - (q0 + s * (qt[-1] - q0))
    inner = slice(n_transit // 4, 3 * n_transit // 4)   # away from the ends (sin(pi s) ~ 0)
    bend = rest[inner] / np.sin(np.pi * s[inner])
    return bool(np.abs(bend - bend.mean(0)).max() < tol * max(1.0, np.abs(bend).max()) + 1e-9)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", help="a recorded dataset directory (meta.json, demos/)")
    ap.add_argument("--limit", type=int, default=None, help="the first N demos only")
    ap.add_argument("--steps", type=int, default=200, help="the model's phase steps T")
    ap.add_argument("--reference", default=None,
                    help="take the mean phase boundaries from this dataset's demos (e.g. the "
                         "train split when scoring a test split), or from the --json output "
                         "of a run on it; default: the dataset's own")
    ap.add_argument("--path-bump-only", action="store_true",
                    help="take away only the Cartesian bump, keep the joint-space bend (the "
                         "first version's figure)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    joint_bend = not args.path_bump_only
    import torch
    torch.set_num_threads(1)
    path = Path(args.dataset)
    planned, skipped = plan_dataset(path, args.limit, joint_bend)
    if args.reference is None:
        mean_bounds = np.mean([p[2] for p in planned], axis=0)
    elif args.reference.endswith(".json"):
        mean_bounds = np.array(json.loads(Path(args.reference).read_text())["mean_boundaries"])
    else:
        mean_bounds = np.mean([p[2] for p in plan_dataset(Path(args.reference), None,
                                                          joint_bend)[0]], axis=0)
    phase = np.linspace(0.0, 1.0, args.steps)
    rows = {"bump": [], "timing": [], "both": []}
    for with_bump, without, own, _ in planned:
        truth = resample(with_bump, phase)
        shifted = retime(own, mean_bounds, phase)
        rms = lambda a: float(np.sqrt(((a - truth) ** 2).sum(-1).mean()) * 100)  # noqa: E731
        rows["bump"].append(rms(resample(without, phase)))
        rows["timing"].append(rms(resample(with_bump, shifted)))
        rows["both"].append(rms(resample(without, shifted)))
    joint = [p[3] for p in planned]
    out = {"dataset": str(path), "reference": args.reference, "demos": len(planned),
           "skipped": skipped, "steps": args.steps, "mean_boundaries": mean_bounds.tolist(),
           "bends": "path_bump" if args.path_bump_only else "path_bump, joint_bump",
           "joint_space": int(sum(joint))}
    for key, vals in rows.items():
        v = np.array(vals)
        out[key] = {"mean_cm": float(v.mean()), "sd_cm": float(v.std()),
                    "median_cm": float(np.median(v)), "max_cm": float(v.max())}
        print(f"{key:7s} {v.mean():.2f} +- {v.std():.2f} cm (median {np.median(v):.2f}, "
              f"max {v.max():.2f}) over {len(v)} demos")
    print(f"joint-space transits: {sum(joint)} of {len(joint)} demos")
    if skipped:
        print(f"left out: {skipped} demo(s) whose plan without the bends drew another start")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return out


def plan_dataset(path: Path, limit: int | None, joint_bend: bool = True) -> tuple[list, int]:
    """Every demo of a dataset re-planned with and without the bends: [(with (L, 3), without
    (L, 3), arm boundaries in phase (4,), joint-space transit)] and how many were left out."""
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
        with_bump, without, bounds, same, joint = plan_paths(scene, int(d.label), int(d.seed),
                                                             nominal, joint_bend)
        if not np.allclose(with_bump[0], d.arrays["arm_pose"][0, :3], atol=0.02):
            raise SystemExit(f"demo {i}: the re-planned start is not the recorded one (another "
                             f"world version?)")
        if not same:
            skipped += 1
            continue
        planned.append((with_bump, without, bounds / bounds[-1], joint))
        print(f"\rplanned {i + 1}/{len(demos)}", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    return planned, skipped


if __name__ == "__main__":
    main()
