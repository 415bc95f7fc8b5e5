"""Where an executed motion leaves its prediction: TacProMPs + start state on the test demos.

Fits TacProMPs (``--components`` components, the experiment's model config) on the train split,
conditions on each test demo's final touch and its start state (the ``tacpromp_start`` row),
executes the posterior mean from the test demo's start (the evaluation's options: noise, joint
speed and acceleration limits, ``--start-connect``) and prints, per test demo and per tenth of the phase, the flange
position distance [cm] between prediction and test demo (``pd``), execution and test demo
(``ed``, what the results table's whole-trajectory Delta_a^p measures) and execution and
prediction (``ep``: what the executor adds), with how the start was connected.

    python scripts/execution_gap.py --exp hardness --components 3 --root /work/data-cache
    python scripts/execution_gap.py --exp hardness --components 3 --start-connect nullspace
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--exp", default="hardness")
    ap.add_argument("--components", type=int, required=True)
    ap.add_argument("--root", default=str(ROOT / "data"), help="dataset cache (data.root)")
    ap.add_argument("--start-connect", default="fade", choices=["fade", "nullspace"])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--override", nargs="*", default=[], help="config overrides, e.g. seed=1")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    from hydra import compose, initialize_config_dir

    from sim.kinematics import forward_kinematics
    from sim.placement import demo_placement
    from tacpromp_app.config import build_model, scene_config, validate
    from tacpromp_app.datasets import ensure_dataset, read_demos
    from tacpromp_app.evaluation import condition_final, execute_all, robot_truth
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = validate(compose("config", overrides=[f"+exp={args.exp}", f"data.root={args.root}",
                                                    *args.override]))
    scene = scene_config(cfg)
    layout = dict(cfg.model.layout)
    _, train = read_demos(ensure_dataset(cfg, "train"), layout, cfg.data.arm)
    test_ds, test = read_demos(ensure_dataset(cfg, "test"), layout, cfg.data.arm)
    model = build_model(cfg, args.components).fit(train)
    truth = model.preprocess(test)[0]
    measured = robot_truth(model, test_ds, cfg.data.arm)
    arm, hand, tac = (model.layout.slices[g] for g in ("arm", "hand", "tactile"))
    jobs, preds = [], []
    for i, rec in enumerate(test_ds.demos):
        post = condition_final(model, test[i][-1, tac].to(model.mean),
                               (truth[i, 0, arm], truth[i, 0, hand]))
        mean = post.mean.detach().double().cpu()
        preds.append(mean)
        label = int(rec.label)
        jobs.append(dict(arm=mean[:, arm].numpy(), hand=mean[:, hand].numpy(),
                         arm_kind=cfg.data.arm, sensor_noise=cfg.data.sensor_noise,
                         seed=int(rec.seed), controller="position",
                         target=scene.interactions[label].object if label >= 0 else None,
                         placement=demo_placement(rec.arrays, scene),
                         start=(rec.arrays["arm_joints"][0], rec.arrays["hand"][0]),
                         max_joint_speed=cfg.eval.get("max_joint_speed"),
                         max_joint_accel=cfg.eval.get("max_joint_accel"),
                         start_connect=args.start_connect))
    acc = {"pd": [], "ed": [], "ep": []}
    for i, res in enumerate(execute_all(scene, jobs, workers=args.workers)):
        if len(res.arm_joints) != len(preds[i]):
            print(f"test demo {i}: not executed ({res.failure})")
            continue
        ex = forward_kinematics(torch.as_tensor(res.arm_joints, dtype=torch.float64))[:, :3]
        pr, de = preds[i][:, arm][:, :3], measured[i][:, arm][:, :3]
        e = {"pd": (pr - de).norm(dim=-1) * 100, "ed": (ex - de).norm(dim=-1) * 100,
             "ep": (ex - pr).norm(dim=-1) * 100}
        for k in e:
            acc[k].append(e[k].numpy())
        rms = ", ".join(f"{k} {float(v.pow(2).mean().sqrt()):.2f}" for k, v in e.items())
        print(f"test demo {i}: {rms} cm; failure {res.failure}; bridged {res.extra.get('bridged')}"
              f"; start {res.extra.get('start_connect', args.start_connect)}")
    out = {}
    for k, v in acc.items():
        v = np.stack(v)
        tenths = [round(float(x.mean()), 1) for x in np.array_split(v.mean(0), 10)]
        out[k] = {"rms_mean_cm": round(float(np.sqrt((v ** 2).mean(1)).mean()), 2),
                  "per_tenth_cm": tenths}
        print(f"{k}: whole-trajectory RMS, mean over demos {out[k]['rms_mean_cm']} cm; per tenth "
              f"of the phase {tenths}")
    return out


if __name__ == "__main__":
    main()
