#!/usr/bin/env python
"""Choose ``eval.localisation`` on a *train* split: fit on 3/4 of a recorded train set
(4 folds, a fixed permutation), predict the other 1/4 from each demo's own final touch and start
state, as the ``tacpromp_start`` row does (``tacpromp_app.evaluation.condition_final``), with
and without covariance localisation. No test demo is read.

    python scripts/start_localisation_split.py --exp hardness \\
        --dataset data/hardness-train-7adb2e3ac4 --components 7 --half-widths 0.25,0.3,0.35
    ... --half-widths 0.3 --figure docs/img/start_localisation.png     # the error per phase
    ... --blend --blend-lengths 0.2,0.3,0.4,0.5,0.6 --exact-grasp      # the blend from the start

Prints per variant (touch only; touch + start as fitted; touch + start localised at each
half-width): the arm position error of the posterior mean against the held-out demo over the
trajectory, at the grasp (the last step) and per tenth of the phase (cm), the final hand error
(rad), and in how many predictions the component differs from the touch-only one. With
``--blend-lengths`` also the touch-only path blended from the start over each phase length (the
executor's ``START_BLEND`` is 0.4); with ``--exact-grasp`` that blended path with its grasp
error taken out (what is left is the transit's own error, to compare with the demonstrator's
random timing and bends, ``scripts/demonstrator_floor.py``).
"""
from __future__ import annotations

import argparse
import warnings

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--exp", required=True, help="hardness | multi_object (the config of conf/exp)")
    ap.add_argument("--dataset", required=True, help="a recorded train dataset directory")
    ap.add_argument("--components", type=int, required=True)
    ap.add_argument("--half-widths", default="0.25,0.3,0.35")
    ap.add_argument("--folds", type=int, default=4)
    ap.add_argument("--figure", default=None, help="save the mean error per phase step here")
    ap.add_argument("--blend", action="store_true",
                    help="score each predicted arm pose path as the executor runs it from the "
                         "demo's start: sim.blend.blend_from over START_BLEND (pose arms)")
    ap.add_argument("--blend-lengths", default=None,
                    help="also score the touch-only posterior blended from the start over each "
                         "of these phase lengths (comma-separated; the executor's START_BLEND "
                         "is one of them): how long the connection from the start should be")
    ap.add_argument("--exact-grasp", action="store_true",
                    help="also score the blended touch-only path with its grasp error taken "
                         "out (the offset of its last position from the demo's, added in by "
                         "the blend's own minimum-jerk profile): what is left is the transit")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore", category=UserWarning)
    from pathlib import Path

    from hydra import compose, initialize_config_dir

    from tacpromp_app.config import model_kwargs
    from tacpromp_app.datasets import read_demos
    from tacpromp_app.evaluation import condition_final
    from sim.blend import START_BLEND, blend_from, start_fade
    from tacpromp_torch import TacProMPMixture

    conf = Path(__file__).resolve().parents[1] / "conf"
    with initialize_config_dir(config_dir=str(conf), version_base=None):
        cfg = compose("config", overrides=[f"+exp={args.exp}"])
    _, demos = read_demos(args.dataset, dict(cfg.model.layout), cfg.data.arm)
    kw = model_kwargs(cfg)
    widths = [float(x) for x in args.half_widths.split(",")]
    lengths = [float(x) for x in args.blend_lengths.split(",")] if args.blend_lengths else []
    n = len(demos)
    perm = np.random.default_rng(0).permutation(n)
    res: dict[str, dict[str, list]] = {}
    for f in range(args.folds):
        test = perm[f::args.folds]
        train = np.setdiff1d(perm, test)
        model = TacProMPMixture(args.components, **kw).fit([demos[i] for i in train])
        sl = model.layout.slices
        pos = slice(sl["arm"].start, sl["arm"].start + 3)
        truths = model.preprocess([demos[i] for i in test])[0]
        for truth in truths:
            s = truth[-1, sl["tactile"]]
            start = (truth[0, sl["arm"]], truth[0, sl["hand"]])
            ref = condition_final(model, s)
            posts = [("touch", ref), ("start", condition_final(model, s, start))] + \
                [(f"start, L={w}", condition_final(model, s, start, localisation=w))
                 for w in widths]
            extra = [(f"touch, blend {b}", ref) for b in lengths]
            if args.exact_grasp:
                extra.append(("touch, blend, exact grasp", ref))
            for name, post in posts + extra:
                path = post.mean[:, sl["arm"]]
                exact = name == "touch, blend, exact grasp"
                length = START_BLEND if exact or args.blend else None
                if name.startswith("touch, blend "):
                    length = float(name.split()[-1])
                if length is not None:
                    path = torch.as_tensor(blend_from(path.numpy().copy(),
                                                      truth[0, sl["arm"]].numpy(), length))
                if exact:
                    rise = torch.as_tensor(1 - start_fade(len(path), START_BLEND))[:, None]
                    path = path.clone()
                    path[:, :3] += rise * (truth[-1, pos] - path[-1, :3])
                e = (path[:, :3] - truth[:, pos]).norm(dim=-1) * 100
                r = res.setdefault(name, {k: [] for k in ("traj", "grasp", "hand", "other",
                                                          "tenths", "steps")})
                r["steps"].append(e.numpy())
                r["traj"].append(float(e.mean()))
                r["grasp"].append(float(e[-1]))
                r["hand"].append(float((post.mean[-1, sl["hand"]] - truth[-1, sl["hand"]]).norm()))
                r["other"].append(int(post.component) != int(ref.component))
                r["tenths"].append(e[: len(e) // 10 * 10].reshape(10, -1).mean(-1).numpy())
    print(f"{args.dataset} ({args.components} components, {n} demos, {args.folds} folds)")
    for k, v in res.items():
        print(f"  {k:14s} trajectory {np.mean(v['traj']):.3f} cm  "
              f"grasp {np.mean(v['grasp']):.3f} cm"
              f"  hand {np.mean(v['hand']):.3f} rad  other component {sum(v['other'])}/"
              f"{len(v['other'])}  tenths {np.round(np.mean(v['tenths'], 0), 1).tolist()}")
    if args.figure:
        figure(res, args).savefig(args.figure, dpi=110, bbox_inches="tight")
        print(f"figure: {args.figure}")


def figure(res: dict, args):
    """The mean arm position error (cm) per phase step of every variant."""
    from matplotlib.figure import Figure
    fig = Figure(figsize=(7.5, 3.6))
    ax = fig.add_subplot()
    styles = {"touch": dict(color="0.55", ls="--"), "start": dict(color="tab:red")}
    for name, v in res.items():
        err = np.mean(v["steps"], 0)
        phase = np.linspace(0, 1, len(err))
        labels = {"touch": "touch only (TacProMPs)",
                  "start": "touch + start, covariances as fitted"}
        label = labels[name] if name in labels else \
            f"touch + start, localised (half-width {name.split('=')[1]})"
        ax.plot(phase, err, label=f"{label}: {np.mean(v['traj']):.2f} cm",
                **styles.get(name, dict(color="tab:blue")))
    ax.set_xlabel("phase (0: start of the motion, 1: final grasp)")
    ax.set_ylabel("arm position error (cm)")
    name = args.dataset.rstrip("/").split("/")[-1]
    ax.set_title(f"Held-out train demos of {name} ({args.components} components, "
                 f"{args.folds} folds): posterior mean vs demo", fontsize=9)
    ax.legend(fontsize=8, title="mean over the trajectory", title_fontsize=8)
    ax.grid(alpha=0.3)
    return fig


if __name__ == "__main__":
    main()
