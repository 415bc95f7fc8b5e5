"""Choose the touch closure's options on a TRAIN split: fit TacProMPs on part of it, condition on
the rest's final touch, execute the posterior mean open loop and with each touch-closure hold.

    python scripts/touch_closure_split.py hardness /work/data-cache/hardness-train-7adb2e3ac4 \
        --components 3 --fit 45 --held 15 --holds open force torque command

The test split stays untouched. Per held-out demo: ATRE (eq. 11, norm, N) and the mean error of
the fingertip force norms [N] of each execution (same noise and seed as an evaluation); then
the means over the executions that held (``failures`` counted apart). Lines go to ``--out``
(appended) and stdout.
"""
from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene")
    ap.add_argument("train")
    ap.add_argument("--components", type=int, required=True)
    ap.add_argument("--fit", type=int, default=45)
    ap.add_argument("--held", type=int, default=15)
    ap.add_argument("--holds", nargs="+", default=["open", "force", "torque", "command"])
    ap.add_argument("--seed", type=int, default=0, help="seed of the random split")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)

    import torch
    warnings.simplefilter("ignore")
    torch.set_num_threads(1)
    from scripts.touch_model import compose_config
    from sim.executor import execute
    from tacpromp_app.config import build_model, scene_config
    from tacpromp_app.datasets import read_demos
    from tacpromp_app.evaluation import condition_final
    from tacpromp_torch.metrics import atre

    cfg = compose_config(args.scene, "/unused")
    scene = scene_config(cfg)
    ds, demos = read_demos(args.train, cfg.model.layout, cfg.data.arm)
    perm = torch.randperm(len(demos), generator=torch.Generator().manual_seed(args.seed)).tolist()
    fit, held = perm[:args.fit], perm[args.fit:args.fit + args.held]
    model = build_model(cfg, args.components).fit([demos[i] for i in fit])
    tac, hand, arm = (model.layout.slices[k] for k in ("tactile", "hand", "arm"))

    def norms(v):
        return np.linalg.norm(np.asarray(v, dtype=float).reshape(5, 3), axis=1) / 1000.0

    def say(text):
        print(text, flush=True)
        if args.out:
            with open(args.out, "a") as f:
                f.write(text + "\n")

    res = {h: [] for h in args.holds}
    for i in held:
        s = demos[i][-1, tac].to(model.mean)
        post = condition_final(model, s)
        rec = ds.demos[i]
        line = [f"train demo {i} (interaction {int(rec.label)})"]
        for h in args.holds:
            kw = {} if h == "open" else dict(
                controller="touch", touch_target=post.mean[-1, tac].detach().cpu().numpy(),
                touch_hold=h)
            r = execute(scene, post.mean[:, arm].detach().cpu().numpy(),
                        post.mean[:, hand].detach().cpu().numpy(), arm_kind=cfg.data.arm,
                        sensor_noise=cfg.data.sensor_noise, seed=int(rec.seed),
                        target=scene.interactions[int(rec.label)].object, **kw)
            got = r.tactile[-1] if len(r.tactile) else np.zeros(15)
            e = float(atre(s.double().cpu() / 1000, torch.as_tensor(got) / 1000))
            n = float(np.abs(norms(got) - norms(s.cpu().numpy())).mean())
            res[h].append((e, n, r.failure))
            line.append(f"{h} {e:.2f} N (norms {n:.2f} N){' ' + r.failure if r.failure else ''}")
        say(" | ".join(line))
    summary = {}
    for h, v in res.items():
        ok = [x for x in v if x[2] is None]
        summary[h] = {"atre_mean": float(np.mean([x[0] for x in ok])) if ok else None,
                      "norm_error_mean": float(np.mean([x[1] for x in ok])) if ok else None,
                      "failures": len(v) - len(ok), "n": len(v)}
    say(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
