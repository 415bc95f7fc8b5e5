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
* with ``--clearance A:B``: at every second commanded step from A to B (the executed steps: a
  motion slowed by the speed limit has more of them than the motion), the robot put at its
  commanded joints and hand with the objects where the world placed them (nothing simulated),
  the nearest distance [cm] of the hand and of the arm's own links to each object within 30 cm,
  and which link; negative: inside (session #19 found the thumb inside a late bridge's target
  this way).

    python scripts/replay_execution.py RUN_DIR --row tacpromp --demo 5 --clearance 60:110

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


def replay(run_dir: str | Path, row: str, demo: int, clearance: tuple[int, int] | None = None
           ) -> dict:
    """The report (a dict, see the module text) of execution ``demo`` of ``row`` in ``run_dir``;
    with ``clearance`` (first, last commanded step) also its ``"clearance"`` rows
    (:func:`command_clearance`)."""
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
        near = None
        if clearance is not None:
            cmd = np.asarray(res.extra["arm_command"])
            hand_cmd = np.asarray(res.extra["hand_command"])
            world.p.restoreState(world.state_id)        # the objects where the world placed them
            steps = range(max(0, clearance[0]), min(len(cmd), clearance[1] + 1), 2)
            near = command_clearance(world, cmd, hand_cmd, steps)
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
        **({} if near is None else {"clearance": near}),
    }


def command_clearance(world, q_arm: np.ndarray, hand: np.ndarray, steps, reach: float = 0.3
                      ) -> list[dict]:
    """Per step t of ``steps``: the robot put at ``q_arm[t]`` / ``hand[t]`` (nothing simulated),
    {"step": t, object: {"hand": (cm, link), "arm": (cm, link)}} for each object within
    ``reach`` [m] of the robot: the nearest distance of the hand (every link but the arm's own,
    ``sim.executor.arm_links``) and of the arm's links, negative inside, with the link's name
    (PyBullet's closest points)."""
    from sim.executor import arm_links
    p, r = world.p, world.robot
    arm = set(arm_links(world))
    name = {j: p.getJointInfo(r.body, j)[12].decode() for j in range(p.getNumJoints(r.body))}
    rows = []
    for t in steps:
        r.reset(q_arm[t], hand[t])
        row = {"step": int(t)}
        for obj, o in world.objects.items():
            best = {}
            for c in p.getClosestPoints(r.body, o.body, reach):
                part = "arm" if c[3] in arm else "hand"
                if part not in best or c[8] < best[part][0]:
                    best[part] = (float(c[8]), name.get(c[3], "base"))
            if best:
                row[obj] = {part: (d * 100, link) for part, (d, link) in best.items()}
        rows.append(row)
    return rows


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
    ap.add_argument("--clearance", default=None, metavar="A:B",
                    help="the hand's and the arm's nearest distance to each object at every "
                         "second commanded step from A to B")
    args = ap.parse_args(argv)
    span = None
    if args.clearance is not None:
        try:
            a, b = (int(v) for v in args.clearance.split(":"))
        except ValueError:
            raise SystemExit(f"--clearance wants two steps A:B, got {args.clearance!r}") from None
        if not 0 <= a <= b:
            raise SystemExit(f"--clearance wants 0 <= A <= B, got {args.clearance!r}")
        span = (a, b)
    torch.set_num_threads(1)
    out = replay(args.run_dir, args.row, args.demo, span)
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
    for row in out.get("clearance", []):
        print(f"step {row['step']:4d}: " + " | ".join(
            f"{obj} " + ", ".join(f"{part} {cm:+.1f} cm ({link})" for part, (cm, link)
                                  in sorted(parts.items()))
            for obj, parts in row.items() if obj != "step"))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
