"""Model-level check of the context options on recorded demos with moved objects, without
execution: fit on a random part of a TRAIN split, predict the rest (the test split stays
untouched), and report recognition, the grasp position error (final step) and the
whole-trajectory position error of each conditioning.

    python tests/benchmarks/context_split.py /work/data-cache/hardness-train-3354da7d2e \
        --fit 45 --repeats 4 --components 3 --frames world object

The dataset must record its context (``info.context.groups`` in ``meta.json``, e.g. the
moved-object scenes). Components are mapped to interactions by the majority label of the demos
each one is most responsible for in the fitted part. Models (``--marginals``): ``component``
(every component its own marginal of the context), ``shared`` (the context's marginal shared
by the components: ``shared_marginal=[context groups]``), ``shared_start`` (the context's and
the start state's: ``+ ["arm", "hand"]``). ``--localise L ...``: the rows that select by touch
also conditioned on ``model.localised(L, context_phase=--context-phase)``. ``--blend``: every
predicted arm path scored as the executor runs it from the demo's start (``blend_from``, the
start's offset fading out over ``START_BLEND``). 1 torch thread;
prints the CPU time of each fit.
"""
from __future__ import annotations

import argparse
import time
import warnings


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("--fit", type=int, default=45, help="demos to fit on (the rest is predicted)")
    ap.add_argument("--repeats", type=int, default=4)
    ap.add_argument("--components", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", nargs="+", default=["world"],
                    choices=["world", "object", "start_object"])
    ap.add_argument("--outer", action="store_true",
                    help="fit on the demos whose objects stand nearest their mean placement, "
                         "predict the farthest (extrapolation; one split, --repeats ignored)")
    ap.add_argument("--marginals", nargs="+", default=["component", "shared", "shared_start"],
                    choices=["component", "shared", "shared_start"])
    ap.add_argument("--localise", nargs="*", type=float, default=[],
                    help="also the rows that select by touch, conditioned on the model localised "
                         "at these half-widths (TacProMPMixture.localised; the fitted model's "
                         "touch chooses the component)")
    ap.add_argument("--context-phase", type=float, default=1.0,
                    help="where the context sits in the localisation's taper (phase 0-1)")
    ap.add_argument("--blend", action="store_true",
                    help="score each predicted arm pose path as the executor runs it from the "
                         "demo's start: sim.blend.blend_from over START_BLEND")
    args = ap.parse_args()

    import torch
    torch.set_num_threads(1)
    warnings.simplefilter("ignore")
    from sim.blend import START_BLEND, blend_from
    from tacpromp_torch import TacProMPMixture, load_dataset

    ds = load_dataset(args.dataset)
    layout = {"tactile": 15, "hand": 5, "arm": 7}
    demos = ds.trajectories(layout)
    ctx = ds.context()
    groups = list(ctx)
    noise = {g: [1e-6, 1e-6, 7.6e-5] for g in ctx}           # 1 mm, 1 mm, 0.5 deg
    labels = ds.labels
    n = len(demos)
    tac, hand, pos, arm = slice(0, 15), slice(15, 20), slice(20, 23), slice(20, 27)
    shared = {"component": None, "shared": groups, "shared_start": groups + ["arm", "hand"]}
    g = torch.Generator().manual_seed(args.seed)
    print(f"{args.dataset}: {n} demos, fit on {args.fit}, predict {n - args.fit}, "
          f"{args.components} components")
    print("| repeat | frame | marginal | conditioned on | recognised | grasp [cm] | whole [cm] |\n"
          "|---|---|---|---|---|---|---|")
    totals: dict = {}
    if args.outer:      # farthest placement (x, y) of any object from its mean, per demo
        off = torch.stack([(v[:, :2] - v[:, :2].mean(0)).norm(dim=-1) for v in ctx.values()])
        far = off.max(0).values
        print(f"outer split: fit on offsets <= {float(far.sort().values[args.fit - 1]):.3f} m, "
              f"predict {float(far.sort().values[args.fit]):.3f} .. {float(far.max()):.3f} m")
    for rep in range(1 if args.outer else args.repeats):
        perm = far.argsort() if args.outer else torch.randperm(n, generator=g)
        a, b = perm[:args.fit], perm[args.fit:]
        ca = {k: v[a] for k, v in ctx.items()}
        cb = {k: v[b] for k, v in ctx.items()}
        for frame in args.frames:
            for marginal in args.marginals:
                model = TacProMPMixture(args.components, layout, seed=0,
                                        context={k: 3 for k in ctx}, context_noise=noise,
                                        arm_frame=frame, shared_marginal=shared[marginal],
                                        frame_context=groups if frame != "world" else None)
                cpu = time.process_time()
                model.fit([demos[i] for i in a], context=ca)
                cpu = time.process_time() - cpu
                comp_a = model.responsibilities([demos[i] for i in a], context=ca).argmax(-1)
                to_label = {c: int(torch.mode(labels[a][comp_a == c]).values)
                            for c in comp_a.unique().tolist()}
                truth = model.preprocess([demos[i] for i in b], context=cb)[0]
                s, a0, h0 = truth[:, -1, tac], truth[:, 0, arm], truth[:, 0, hand]
                start = {"tactile": s, "arm": a0, "hand": h0}
                at = {"tactile": -1, "arm": 0, "hand": 0}
                runs = {
                    "touch": model.condition({"tactile": s}),
                    "touch + pose": model.condition({"tactile": s}, context=cb),
                    "touch + pose, select touch": model.condition(
                        {"tactile": s}, context=cb, select=["tactile"]),
                    "touch + pose + start": model.condition(start, at=at, context=cb),
                    "touch + pose + start, select touch + pose": model.condition(
                        start, at=at, context=cb, select=["tactile", *ctx]),
                    "touch + pose + start, select touch": model.condition(
                        start, at=at, context=cb, select=["tactile"]),
                }
                for half in args.localise:
                    loc = model.localised(half, context_phase=args.context_phase)
                    tag = f"localised {half:g} (context at {args.context_phase:g})"
                    for name, obs, kw in (("touch + pose", {"tactile": s}, {}),
                                          ("touch + pose + start", start, {"at": at})):
                        chosen = runs[f"{name}, select touch"].component
                        runs[f"{name}, select touch, {tag}"] = loc.condition(
                            obs, context=cb, component=chosen, **kw)
                for name, post in runs.items():
                    pred = torch.tensor([to_label.get(c, -1) for c in post.component.tolist()])
                    path = post.mean[..., arm]
                    if args.blend:          # as the executor runs it from the demo's start
                        path = torch.stack([torch.as_tensor(blend_from(
                            p.numpy().copy(), t0.numpy(), START_BLEND))
                            for p, t0 in zip(path, truth[:, 0, arm])])
                    grasp = (path[:, -1, :3] - truth[:, -1, pos]).norm(dim=-1) * 100
                    whole = (path[..., :3] - truth[..., pos]).norm(dim=-1).mean(-1) * 100
                    ok = int((pred == labels[b]).sum())
                    print(f"| {rep} | {frame} | {marginal} | {name} | {ok}/{len(b)} | "
                          f"{float(grasp.mean()):.2f} | {float(whole.mean()):.2f} |")
                    t = totals.setdefault((frame, marginal, name), [0, 0, 0.0, 0.0])
                    t[0] += ok
                    t[1] += len(b)
                    t[2] += float(grasp.sum())
                    t[3] += float(whole.sum())
                print(f"|   | {frame} | {marginal} | (fit: {cpu:.1f} s CPU, {model.n_iter_} EM "
                      f"iterations) | | | |", flush=True)
    print("\nTotals over the repeats:\n"
          "| frame | marginal | conditioned on | recognised | grasp [cm] | whole [cm] |\n"
          "|---|---|---|---|---|---|")
    for (frame, marginal, name), (ok, m, gs, ws) in totals.items():
        print(f"| {frame} | {marginal} | {name} | {ok}/{m} | {gs / m:.2f} | {ws / m:.2f} |")


if __name__ == "__main__":
    main()
