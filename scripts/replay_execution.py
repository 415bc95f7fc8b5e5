"""Replay one execution of a finished run and tell where it went wrong.

    python scripts/replay_execution.py RUN_DIR --row tacpromp_context --demo 7 [--json out.json]

Rebuilds the evaluation's job for test demo ``--demo`` of results row ``--row`` from the run's
``config.yaml``, its checkpoints and the test dataset its ``results.json`` names, with the
evaluation's own builder (``tacpromp_app.evaluation.condition_job``: the same conditioning,
executor options, seed, placement and start), executes it in a world built here and reports:

* the failure and the final flange position error against the test demo, beside the figures
  ``results.json`` holds for that execution (they must be equal: the replay checks itself);
* the IK's worst miss and the bridged stretches;
* the arm joints that did not reach their command at the end (commanded minus executed);
* the robot's contacts at the end: robot link, other body, summed normal force [N];
* per tenth of the executed steps, the distance [cm] between the commanded flange (FK of the
  commanded joints) and the executed one, both at every executed step (before 2026-12-22 #13 a
  motion slowed by the joint speed limit was compared at mismatched steps, which showed gaps
  of several cm that were not there).

Pose runs (``data.arm=pose``) of the simulated scenes only.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def replay(run_dir: str | Path, row: str, demo: int) -> dict:
    """The report (a dict, see the module text) of execution ``demo`` of ``row`` in ``run_dir``."""
    from omegaconf import OmegaConf

    from sim.kinematics import forward_kinematics
    from sim.placement import placed_scene
    from sim.scenes import World
    from sim.executor import execute
    from tacpromp_app.config import grasp_branches, scene_config
    from tacpromp_app.datasets import read_demos
    from tacpromp_app.evaluation import ROWS, condition_job
    from tacpromp_torch.checkpoint import load_model

    run = Path(run_dir)
    cfg = OmegaConf.load(run / "config.yaml")
    results = json.loads((run / "results.json").read_text())
    if row not in ROWS:
        raise SystemExit(f"--row must be one of {sorted(ROWS)}, got {row!r}")
    if cfg.data.arm != "pose":
        raise SystemExit("only pose runs (data.arm=pose) are replayed")
    tac_model = load_model(run / "tacpromp.ckpt")
    model = load_model(run / f"{ROWS[row][0]}.ckpt")
    test_ds, test_demos = read_demos(results["test_dataset"], tac_model.layout.sizes, cfg.data.arm)
    if not 0 <= demo < len(test_demos):
        raise SystemExit(f"--demo must be in 0 .. {len(test_demos) - 1}, got {demo}")
    truth = tac_model.preprocess(test_demos)[0]
    record = test_ds.demos[demo]
    scene = scene_config(cfg)
    # the evaluation's own job; the world is built here (where the objects stood) to read it
    _, post, job, _ = condition_job(cfg, scene, row, model, test_demos[demo], record, truth[demo])
    if cfg.eval.get("posture_prior"):       # as the evaluation: the interaction's grasp posture
        from tacpromp_app.evaluation import grasp_postures, posture_of
        train_ds, _ = read_demos(results["train_dataset"], tac_model.layout.sizes, cfg.data.arm)
        postures = grasp_postures(train_ds, branches=grasp_branches(cfg))
        if postures is not None:
            logged_row = next(d for d in results["per_demo"]
                              if d["model"] == row and d["demo"] == demo)
            job["posture"] = posture_of(postures, logged_row.get("interaction"))
    placement = job.pop("placement")
    label = int(record.label)
    world = World.build(placed_scene(scene, placement) if placement else scene)
    try:
        res = execute(world.scene, world=world, **job)
        names = {o.body: n for n, o in world.objects.items()}
        contacts: dict[str, float] = {}
        for c in world.p.getContactPoints(bodyA=world.robot.body):
            link = (world.p.getJointInfo(world.robot.body, c[3])[12].decode()
                    if c[3] >= 0 else "base")
            other = names.get(c[2], "robot" if c[2] == world.robot.body else f"body {c[2]}")
            key = f"{link} | {other}"
            contacts[key] = contacts.get(key, 0.0) + float(c[9])
    finally:
        world.close()
    commanded = np.asarray(res.extra["arm_command"])
    executed = res.arm_pose[:, :3]
    tenths = command_gap_tenths(res)
    ik = np.asarray(res.extra["ik_error"])
    logged = next((d for d in results["per_demo"] if d["model"] == row and d["demo"] == demo),
                  None)
    final = float(np.linalg.norm(executed[-1] - record.arrays["arm_pose"][-1, :3]) * 100)
    return {
        "run": str(run), "row": row, "demo": demo, "label": label,
        "component": int(post.component),
        "failure": res.failure,
        "final_position_error_cm": final,
        "results_json": None if logged is None else
        {"failure": logged.get("failure"), "arm_position_cm": logged.get("arm_position_cm")},
        "ik_miss_max": [float(v) for v in np.nanmax(np.where(np.isinf(ik), np.nan, ik), 0)],
        "bridged": res.extra.get("bridged"),
        "joints_off_at_end_rad": (commanded[-1] - res.arm_joints[-1]).tolist(),
        "contacts_at_end_N": contacts,
        "command_to_execution_cm_per_tenth": tenths,
    }


def command_gap_tenths(res) -> list[float]:
    """Mean distance [cm] between the commanded flange (FK of the commanded joints) and the
    executed one, per tenth of the executed steps. The command and the arm are compared at
    every executed step: a motion slowed by the joint speed limit has more executed steps than
    motion steps, and ``res.arm_joints`` is read at the motion's steps only."""
    from sim.kinematics import forward_kinematics
    commanded = np.asarray(res.extra["arm_command"])
    retimed = res.extra.get("retimed")
    joints = np.asarray(retimed["arm_joints"]) if retimed else np.asarray(res.arm_joints)
    if len(joints) != len(commanded):
        raise ValueError(f"{len(commanded)} commanded steps but {len(joints)} executed ones")
    fk_cmd = forward_kinematics(torch.as_tensor(commanded)).numpy()[:, :3]
    fk_run = forward_kinematics(torch.as_tensor(joints)).numpy()[:, :3]
    gap = np.linalg.norm(fk_cmd - fk_run, axis=1) * 100
    return [float(g.mean()) for g in np.array_split(gap, 10)]


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir")
    ap.add_argument("--row", default="tacpromp")
    ap.add_argument("--demo", type=int, default=0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    out = replay(args.run_dir, args.row, args.demo)
    logged = out["results_json"]
    print(f"\n{out['row']} demo {out['demo']} (label {out['label']}, component "
          f"{out['component']}): {out['failure'] or 'held'}; final flange "
          f"{out['final_position_error_cm']:.2f} cm off the demo's"
          + ("" if logged is None else f" (results.json: {logged['failure'] or 'held'}, "
                                       f"{logged['arm_position_cm']:.2f} cm)"))
    print(f"IK worst miss {out['ik_miss_max'][0] * 1000:.2f} mm / {out['ik_miss_max'][1]:.3f} "
          f"rad; bridged {out['bridged']}")
    print("joints off their command at the end [rad]: "
          + ", ".join(f"{v:+.3f}" for v in out["joints_off_at_end_rad"]))
    print("contacts at the end: " + (", ".join(f"{k} {v:.1f} N" for k, v in
                                               out["contacts_at_end_N"].items()) or "none"))
    print("commanded -> executed flange per tenth [cm]: "
          + " ".join(f"{v:.1f}" for v in out["command_to_execution_cm_per_tenth"]))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
