"""Execute recorded demonstrations' own trajectories and compare with what they recorded.

The ceiling of any inferred motion: how well the executor (IK + controller) reproduces a motion
that is known to grasp. Per demo: grasped or why not, the IK's worst miss, the final arm
position error (FK of the executed joints vs the recorded pose) and the final tactile error.

    python scripts/replay_demos.py /path/to/dataset [--arm pose|joints] [--noise default]
                                   [--limit 10]

A dataset recorded by sim.record names in its meta.json the scene config it was recorded with.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from sim.executor import execute
from tacpromp_torch.data import load_dataset


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--arm", default="pose", choices=("pose", "joints"))
    ap.add_argument("--noise", default="default")
    ap.add_argument("--limit", type=int, default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    ds = load_dataset(args.dataset)
    scene = ds.meta.get("info", {}).get("scene_config")
    if scene is None:
        raise SystemExit(f"{args.dataset}/meta.json names no scene config: cannot rebuild its world")
    demos = ds.demos[:args.limit] if args.limit else ds.demos
    rows = []
    for i, d in enumerate(demos):
        t0 = time.perf_counter()
        arm = d.arrays["arm_pose" if args.arm == "pose" else "arm_joints"]
        r = execute(scene, arm, d.arrays["hand"], arm_kind=args.arm, sensor_noise=args.noise,
                    seed=int(d.seed))
        ik = r.extra.get("ik_error", np.zeros((1, 2)))
        pos = (float(np.linalg.norm(r.arm_pose[-1, :3] - d.arrays["arm_pose"][-1, :3])) * 100
               if len(r.arm_pose) else float("nan"))
        tac = (float(np.linalg.norm((r.tactile[-1] - d.arrays["tactile"][-1]).reshape(5, 3),
                                    axis=1).mean() / 1000) if len(r.tactile) else float("nan"))
        rows.append({"demo": i, "label": int(d.label), "failure": r.failure,
                     "ik_miss_mm": float(ik[:, 0].max() * 1000), "ik_miss_rad": float(ik[:, 1].max()),
                     "final_position_cm": pos, "final_tactile_N": tac,
                     "seconds": time.perf_counter() - t0})
        print(json.dumps(rows[-1]))
    ok = [r for r in rows if r["failure"] is None]
    print(f"{len(ok)}/{len(rows)} grasped; final position error {10 * np.mean([r['final_position_cm'] for r in ok]):.2f} mm, "
          f"tactile {np.mean([r['final_tactile_N'] for r in ok]):.2f} N per fingertip (grasped ones)")


if __name__ == "__main__":
    main()
