"""Measure the touch model of the simulated world: smoothness, replay, information, conditioning.

Four measures of how the final fingertip forces (the 15 values the method conditions on) depend
on the motion, on the scenes' recorded datasets (recorded first where not cached):

- smoothness: a test demo's recorded joint trajectory executed (zero sensor noise) as it is and
  shifted, every joint by +-``eps`` rad (random signs, the same shift at every step), and the
  flange path shifted by ``mm`` in a random direction (joints moved by the least-norm
  ``J^+ [dx; 0]`` of the pytorch-kinematics Jacobian, orientation kept): the change of the final
  force per fingertip [N] (norm of the 3-D difference);
- replay: a test demo's own recorded motion (its joints, and its flange poses through the
  executor's IK) executed and its final touch compared with the demo's. With zero noise the
  reference is the same demo re-recorded with zero sensor noise (the noise draws do not touch the
  physics: the re-recorded joints are checked to equal the dataset's); with the default noise it
  is the dataset's noisy recording, as an evaluation compares;
- information: within each interaction of the train split, leave-one-out R^2 of the final grasp
  position (flange x, y, z), the final measured hand angles and the final hand commands from the
  15 final forces [N] of the recorded (noisy) demos, with scikit-learn's ordinary least squares
  and a ridge regression (standardised forces, penalty chosen by an inner leave-one-out,
  ``RidgeCV``). R^2 = 1 - PRESS / total sum of squares per output (the mean predicts
  1 - (n / (n - 1))^2, about -0.11 for 20 demos), averaged over outputs that vary;
- variation (not by default): within each interaction of the train split, what each demo's
  grasp drew (along the part, shift, depth, yaw, tilt; re-drawn from the demo's seed as the
  demonstrator draws it, nothing simulated; the grasp pose so re-drawn is checked against the
  recorded final flange position) predicted from the 15 final forces (LOO R^2, ridge as above),
  and how much of the final flange position's variance each drawn variable explains alone
  (LOO R^2 of the position from that variable, linear);
- conditioning: TacProMPs fitted on the train split, conditioned on each test demo's final touch
  (eq. 10 picks the component); Delta_a^p (final flange position, cm) and Delta_h (final hand,
  rad) of the posterior mean and of the chosen component's prior mean against the test demo
  (predictions, not executions).

    python scripts/touch_model.py                                  # both scenes, small sizes
    python scripts/touch_model.py --scenes hardness --measures smooth replay --smooth-demos 6
    python scripts/touch_model.py --root /work/data-cache --json out.json --components auto

Per-demo lines go to stderr, the summary (one JSON object) to stdout and ``--json``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

MEASURES = ("smooth", "replay", "info", "cond", "phantom", "variation")
DEFAULT_MEASURES = ("smooth", "replay", "info", "cond")


def log(*args) -> None:
    print(*args, file=sys.stderr, flush=True)


def compose_config(scene: str, root: str, overrides: list[str] = ()):
    """The experiment's config of ``scene`` (conf/, ``+exp=scene``), datasets under ``root``."""
    from hydra import compose, initialize_config_dir
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose("config", overrides=[f"+exp={scene}", f"data.root={root}",
                                             "data.workers=1", "progress_bar=false",
                                             *overrides])


def fingertip_change(a_mN, b_mN) -> np.ndarray:
    """(5,) norm of the 3-D difference of two (15,) readings per fingertip [N]."""
    d = (np.asarray(a_mN, float) - np.asarray(b_mN, float)).reshape(5, 3)
    return np.linalg.norm(d, axis=1) / 1000.0


def stats(values) -> dict:
    v = np.asarray(values, dtype=float).ravel()
    if not len(v):
        return {"n": 0}
    return {"mean": float(v.mean()), "median": float(np.median(v)), "max": float(v.max()),
            "n": int(len(v))}


def spread(demos, n: int) -> list:
    """``n`` demos taken in turn from each interaction (the first of each, then the second...)."""
    by = {}
    for d in demos:
        by.setdefault(int(d.label), []).append(d)
    out, k = [], 0
    while len(out) < min(n, len(demos)):
        for lab in sorted(by):
            if k < len(by[lab]) and len(out) < n:
                out.append(by[lab][k])
        k += 1
    return out


def shift_path(q: np.ndarray, dx: np.ndarray) -> tuple[np.ndarray, float]:
    """Joints (T, 7) moving the flange by ``dx`` (3,) [m] at every step, orientation kept:
    least-norm Gauss-Newton steps q <- q + J^+ e on the pytorch-kinematics chain. Returns the
    joints and the worst remaining pose error (position [m] and rotation [rad], the larger)."""
    from sim.kinematics import PandaChain
    kin = PandaChain()
    qt = torch.as_tensor(q, dtype=torch.float64)
    p0, R0 = kin.pose(qt)
    target = p0 + torch.as_tensor(dx, dtype=torch.float64)
    q2 = qt.clone()
    for _ in range(4):
        e = kin.pose_error(q2, target, R0)                          # (T, 6)
        q2 = q2 + (torch.linalg.pinv(kin.jacobian(q2)) @ e[..., None])[..., 0]
    err = float(kin.pose_error(q2, target, R0).abs().max())
    return q2.numpy(), err


def smoothness(scene, demos, eps: float, mm: float, directions: int, seed: int = 0) -> dict:
    """Final-touch change per fingertip [N] for joint shifts of +-eps rad and path shifts of mm."""
    from sim.executor import execute
    rng = np.random.default_rng(seed)
    joint, path, path_err = [], [], []
    for i, d in enumerate(demos):
        q, hand = d.arrays["arm_joints"], d.arrays["hand"]
        base = execute(scene, q, hand, arm_kind="joints", sensor_noise="zero", seed=int(d.seed))
        f0 = base.tactile[-1]
        for _ in range(directions):
            u = rng.choice([-1.0, 1.0], size=7) * eps
            r = execute(scene, q + u, hand, arm_kind="joints", sensor_noise="zero",
                        seed=int(d.seed))
            joint.append(fingertip_change(r.tactile[-1], f0))
            dx = rng.normal(size=3)
            dx *= mm / 1000.0 / np.linalg.norm(dx)
            q2, err = shift_path(q, dx)
            path_err.append(err)
            r = execute(scene, q2, hand, arm_kind="joints", sensor_noise="zero",
                        seed=int(d.seed))
            path.append(fingertip_change(r.tactile[-1], f0))
        log(f"  smooth demo {i} (interaction {d.label}): {eps:g} rad "
            f"{np.mean(joint[-directions:]):.3f} N, {mm:g} mm {np.mean(path[-directions:]):.3f} N "
            f"per fingertip (final force {np.linalg.norm(f0.reshape(5, 3), axis=1).mean() / 1000:.2f} N)")
    return {"eps_rad": eps, "mm": mm, "directions": directions, "n_demos": len(demos),
            "per_eps_N": stats(joint), "per_mm_N": stats(path),
            "path_shift_error_m": float(max(path_err)) if path_err else None}


def replay(scene, demos) -> dict:
    """Final-touch error per fingertip [N] of executing demos' own recorded motions."""
    from sim.demonstrator import demonstrate
    from sim.executor import execute
    from sim.scenes import World
    out = {k: [] for k in ("zero_joints", "zero_pose", "default_joints", "default_pose")}
    grasped = {k: 0 for k in out}
    same = []
    for i, d in enumerate(demos):
        world = World.build(scene)
        try:
            clean, failure, _ = demonstrate(world, int(d.label), int(d.seed), "zero")
        finally:
            world.close()
        if clean is None:
            raise RuntimeError(f"demo {i} (seed {d.seed}) did not re-record: {failure}")
        same.append(float(np.abs(clean.arrays["arm_joints"] - d.arrays["arm_joints"]).max()))
        line = []
        for noise, ref in (("zero", clean.arrays["tactile"][-1]),
                           ("default", d.arrays["tactile"][-1])):
            for kind, arm in (("joints", d.arrays["arm_joints"]), ("pose", d.arrays["arm_pose"])):
                r = execute(scene, arm, d.arrays["hand"], arm_kind=kind, sensor_noise=noise,
                            seed=int(d.seed))
                key = f"{noise}_{kind}"
                grasped[key] += bool(r.grasped)
                err = fingertip_change(r.tactile[-1], ref) if len(r.tactile) else np.full(5, np.nan)
                out[key].append(err)
                line.append(f"{key} {np.mean(err):.3f}")
        log(f"  replay demo {i} (interaction {d.label}): " + ", ".join(line) + " N per fingertip")
    res = {k: stats(v) for k, v in out.items()}
    for k in res:
        res[k]["grasped"] = grasped[k]
    res["rerecorded_joints_max_diff_rad"] = max(same) if same else None
    return res


def loo_r2(X: np.ndarray, Y: np.ndarray, model) -> np.ndarray:
    """Leave-one-out R^2 (1 - PRESS / SS_tot) of each column of Y from X."""
    from sklearn.model_selection import LeaveOneOut, cross_val_predict
    pred = cross_val_predict(model, X, Y, cv=LeaveOneOut())
    pred = pred.reshape(Y.shape)
    ss_res = ((Y - pred) ** 2).sum(0)
    ss_tot = ((Y - Y.mean(0)) ** 2).sum(0)
    return 1.0 - ss_res / ss_tot


def information(ds) -> dict:
    """Within-interaction LOO R^2 of the final grasp from the final forces, per interaction."""
    from sklearn.linear_model import LinearRegression, RidgeCV
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler
    labels = np.array([int(d.label) for d in ds.demos])
    names = ds.meta.get("info", {}).get("interactions")
    models = {"ols": lambda: LinearRegression(),
              "ridge": lambda: make_pipeline(StandardScaler(),
                                             RidgeCV(alphas=np.logspace(-3, 4, 15)))}
    out = {}
    for lab in np.unique(labels):
        demos = [d for d, l in zip(ds.demos, labels) if l == lab]
        X = np.stack([d.arrays["tactile"][-1] for d in demos]) / 1000.0
        targets = {"position": np.stack([d.arrays["arm_pose"][-1, :3] for d in demos]),
                   "hand_measured": np.stack([d.arrays["hand_measured"][-1] for d in demos]),
                   "hand_command": np.stack([d.arrays["hand"][-1] for d in demos])}
        row = {"n": len(demos),
               "position_std_mm": (targets["position"].std(0) * 1000).round(2).tolist()}
        for tname, Y in targets.items():
            keep = Y.std(0) > 1e-9
            if not keep.any():
                continue
            for mname, make in models.items():
                r2 = loo_r2(X, Y[:, keep], make())
                row[f"{tname}_{mname}"] = float(r2.mean())
                if tname == "position":
                    row[f"{tname}_{mname}_xyz"] = r2.round(3).tolist()
        out[names[lab] if names else str(lab)] = row
    return out


def variation(scene, ds) -> dict:
    """Within-interaction LOO R^2 of each demo's drawn grasp variation from its final touch, and
    of the final flange position from each drawn variable (see the module text)."""
    from sklearn.linear_model import LinearRegression, RidgeCV
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler
    from sim.demonstrator import grasp_pose
    from sim.scenes import World
    names = ds.meta.get("info", {}).get("interactions")
    rows, miss = {}, []
    world = World.build(scene)
    try:
        for d in ds.demos:
            lab = int(d.label)
            pose, _, var = grasp_pose(world, scene.interactions[lab], np.random.default_rng(
                int(d.seed)))
            miss.append(float(np.linalg.norm(pose[:3] - d.arrays["arm_pose"][-1, :3])))
            v = {"along": var["along"], "shift": var["shift"], "depth": var["depth"],
                 "yaw": var["yaw"], "tilt_a": var["tilt"] * np.cos(var["tilt_axis"]),
                 "tilt_b": var["tilt"] * np.sin(var["tilt_axis"])}
            rows.setdefault(lab, []).append((d.arrays["tactile"][-1] / 1000.0, v,
                                             d.arrays["arm_pose"][-1, :3]))
    finally:
        world.close()
    ridge = lambda: make_pipeline(StandardScaler(), RidgeCV(alphas=np.logspace(-3, 4, 15)))
    out = {"grasp_pose_vs_recorded_mm": stats(np.array(miss) * 1000.0)}
    for lab, rs in sorted(rows.items()):
        X = np.stack([r[0] for r in rs])
        P = np.stack([r[2] for r in rs])
        keys = list(rs[0][1])
        V = np.array([[r[1][k] for k in keys] for r in rs])
        row = {"n": len(rs)}
        keep = V.std(0) > 1e-12
        r2 = loo_r2(X, V[:, keep], ridge())
        row["from_touch"] = {k: float(x) for k, x in zip(np.array(keys)[keep], r2)}
        # the flange position's variance explained by each drawn variable alone (LOO, linear)
        row["position_from"] = {k: float(loo_r2(V[:, [j]], P, LinearRegression()).mean())
                                for j, k in enumerate(keys) if keep[j]}
        row["position_from_all"] = float(loo_r2(V[:, keep], P, LinearRegression()).mean())
        out[names[lab] if names else str(lab)] = row
    return out


def conditioning(cfg, train_path, test_path, components) -> dict:
    """Delta_a^p and Delta_h of the posterior mean vs the chosen component's prior mean."""
    from tacpromp_app.config import build_model
    from tacpromp_app.datasets import read_demos
    from tacpromp_app.evaluation import component_interactions, condition_final, robot_errors
    from tacpromp_app.train import select_components
    layout = dict(cfg.model.layout)
    train_ds, demos = read_demos(train_path, layout, cfg.data.arm)
    test_ds, test_demos = read_demos(test_path, layout, cfg.data.arm)
    if components == "auto":
        from omegaconf import OmegaConf
        c = OmegaConf.merge(cfg, {"model": {"n_components": "auto"}})
        n = select_components(c, demos)[0]
    elif components == "interactions":
        n = len(set(int(d.label) for d in train_ds.demos))
    else:
        n = int(components)
    torch.manual_seed(int(cfg.seed))
    model = build_model(cfg, n).fit(demos)
    mapping = component_interactions(model, demos, train_ds.labels)
    lay = model.layout
    tac = lay.slices["tactile"]
    truth = model.preprocess(test_demos)[0]
    prior_mean = model.trajectory_distribution()[0]
    rows = []
    for i in range(len(truth)):
        post = condition_final(model, truth[i, -1, tac])
        k = int(post.component)
        e_post = robot_errors(cfg.data.arm, truth[i], post.mean.detach().double(), lay)
        e_prior = robot_errors(cfg.data.arm, truth[i], prior_mean[k].detach().double(), lay)
        rows.append({"demo": i, "label": int(test_ds.demos[i].label), "component": k,
                     "recognised": mapping.get(k, -1) == int(test_ds.demos[i].label),
                     "posterior": e_post, "prior": e_prior})
    res = {"n_components": n, "n_test": len(rows),
           "recognised": int(sum(r["recognised"] for r in rows))}
    for m in ("arm_position_cm", "hand_rad", "arm_position_cm_traj", "hand_rad_traj"):
        post = np.array([r["posterior"][m] for r in rows])
        prior = np.array([r["prior"][m] for r in rows])
        res[m] = {"posterior": float(post.mean()), "prior": float(prior.mean()),
                  "improvement": float(1 - post.mean() / prior.mean())}
    return res


def phantom_scan(scene, demos, threshold: float = 0.5) -> dict:
    """Re-simulate recorded demos (zero sensor noise; the physics is the recording's) and count
    recorded steps where a fingertip reads above ``threshold`` [N] while no PyBullet contact
    point on its pad (penetrating or carrying normal force) existed in any physics step of that
    recorded step, and steps above the motors' ceiling (:meth:`sim.robot.Robot.force_ceiling`).
    The contacts are read by wrapping the world's ``stepSimulation``, apart from the sensors."""
    from sim.demonstrator import demonstrate
    from sim.scenes import World
    rows = []
    for i, d in enumerate(demos):
        world = World.build(scene)
        p, r = world.p, world.robot
        pads = {j: k for k, j in enumerate(r.pads)}
        touched = []
        step = p.stepSimulation

        def stepped():
            step()
            t = np.zeros(5, dtype=bool)
            for c in p.getContactPoints(bodyA=r.body):
                if c[3] in pads and (c[8] < 0 or c[9] > 0):
                    t[pads[c[3]]] = True
            touched.append(t)
        p.stepSimulation = stepped
        try:
            demo, failure, _ = demonstrate(world, int(d.label), int(d.seed), "zero")
            limit = r.force_ceiling()
        finally:
            world.close()
        if demo is None:
            rows.append({"demo": i, "failure": failure})
            continue
        T = len(demo.arrays["tactile"])
        n = world.substeps
        contact = np.array(touched[-T * n:]).reshape(T, n, 5).any(axis=1)
        force = np.linalg.norm(demo.arrays["tactile"].reshape(T, 5, 3), axis=2) / 1000.0
        ph = np.argwhere((force > threshold) & ~contact)
        over = np.argwhere(force > limit)
        rows.append({"demo": i, "label": int(d.label), "phantom_steps": len(ph),
                     "over_limit_steps": len(over),
                     "worst_phantom_N": float(force[tuple(ph.T)].max()) if len(ph) else 0.0,
                     "first": ph[0].tolist() if len(ph) else None,
                     "max_N": float(force.max()),
                     "same_joints": bool(np.array_equal(demo.arrays["arm_joints"],
                                                        d.arrays["arm_joints"]))})
        log(f"  phantom demo {i}: {rows[-1]}")
    ok = [r for r in rows if "phantom_steps" in r]
    return {"n_demos": len(rows), "rerecord_failed": len(rows) - len(ok),
            "demos_with_phantom": sum(r["phantom_steps"] > 0 for r in ok),
            "demos_over_limit": sum(r["over_limit_steps"] > 0 for r in ok),
            "worst_phantom_N": max([r["worst_phantom_N"] for r in ok], default=0.0),
            "max_N": max([r["max_N"] for r in ok], default=0.0),
            "all_same_joints": all(r["same_joints"] for r in ok),
            "flagged": [r for r in rows if r.get("phantom_steps") or r.get("over_limit_steps")
                        or "failure" in r]}


def measure_scene(scene_name: str, args) -> dict:
    from tacpromp_app.config import scene_config
    from tacpromp_app.datasets import ensure_dataset
    from tacpromp_torch.data import load_dataset
    import sim
    cfg = compose_config(scene_name, args.root, args.override)
    scene = scene_config(cfg)
    t0 = time.perf_counter()
    paths = {s: ensure_dataset(cfg, s, progress=False, log=log) for s in ("train", "test")}
    out = {"world_version": sim.WORLD_VERSION, "train": str(paths["train"]),
           "test": str(paths["test"]), "data_s": round(time.perf_counter() - t0, 1)}
    test = load_dataset(paths["test"])
    if "smooth" in args.measures:
        t0 = time.perf_counter()
        out["smoothness"] = smoothness(scene, spread(test.demos, args.smooth_demos), args.eps, args.mm,
                                       args.directions, args.seed)
        out["smoothness"]["seconds"] = round(time.perf_counter() - t0, 1)
    if "replay" in args.measures:
        t0 = time.perf_counter()
        out["replay"] = replay(scene, spread(test.demos, args.replay_demos))
        out["replay"]["seconds"] = round(time.perf_counter() - t0, 1)
    if "phantom" in args.measures:
        t0 = time.perf_counter()
        train = load_dataset(paths["train"]).demos
        out["phantom"] = phantom_scan(scene, train[:args.phantom_demos])
        out["phantom"]["seconds"] = round(time.perf_counter() - t0, 1)
    if "info" in args.measures:
        out["information"] = information(load_dataset(paths["train"]))
    if "variation" in args.measures:
        out["variation"] = variation(scene, load_dataset(paths["train"]))
    if "cond" in args.measures:
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            out["conditioning"] = conditioning(cfg, paths["train"], paths["test"],
                                               args.components)
        out["conditioning"]["seconds"] = round(time.perf_counter() - t0, 1)
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", default=["hardness", "multi_object"])
    ap.add_argument("--root", default=str(ROOT / "data"), help="dataset cache (data.root)")
    ap.add_argument("--measures", nargs="+", default=list(DEFAULT_MEASURES), choices=MEASURES,
                    help="phantom (not by default): re-simulate train demos, count readings "
                         "that are not touch")
    ap.add_argument("--phantom-demos", type=int, default=None, help="train demos to re-simulate "
                    "for phantom (default all)")
    ap.add_argument("--smooth-demos", type=int, default=3, help="test demos, in turn per interaction")
    ap.add_argument("--replay-demos", type=int, default=3, help="test demos, in turn per interaction")
    ap.add_argument("--directions", type=int, default=2, help="random shifts per demo")
    ap.add_argument("--eps", type=float, default=1e-5, help="joint shift [rad]")
    ap.add_argument("--mm", type=float, default=1.0, help="flange path shift [mm]")
    ap.add_argument("--components", default="interactions",
                    help="TacProMPs components: interactions (their number), auto (LOOCV), or N")
    ap.add_argument("--seed", type=int, default=0, help="seed of the random shift directions")
    ap.add_argument("--override", nargs="*", default=[],
                    help="config overrides, e.g. data.demos_per_interaction=4 seed=1")
    ap.add_argument("--json", default=None, help="also write the summary here")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    t0 = time.perf_counter()
    res = {}
    for s in args.scenes:
        log(f"{s}:")
        res[s] = measure_scene(s, args)
    res["seconds"] = round(time.perf_counter() - t0, 1)
    text = json.dumps(res, indent=1)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    return res


if __name__ == "__main__":
    main()
