"""Cost of context: fitting with and without it, and the latency of conditioning on touch +
object pose + the robot's start state, at the paper's size.

    python tests/benchmarks/bench_context.py                 # N=60, T=200, 27 channels, K=50, 3 components
    python tests/benchmarks/bench_context.py --repeats 5 --json out.json
    python tests/benchmarks/bench_context.py --dataset /work/data-cache/hardness-train-16508c0f85

Synthetic multimodal demos (``tacpromp_torch.synthetic``, 3 modes x 20, resampled to T=200) with
a random planar object pose per demo (x, y [m], yaw [rad]) added to the arm's x, y; float64, one
torch thread. Fit times are the median of ``--repeats`` fits (default EM settings: 5 + 5
restarts). With ``--dataset`` the fits use recorded demos instead (the first 60, the arm's
x, y shifted by the random pose's x, y, as if the object had moved), for EM on realistic data;
condition latencies over 200 calls after a warm-up (median and minimum wall time,
median CPU time: on a shared machine the minimum is the least disturbed), posterior mean and
variance of every channel. ``plain_touch`` is the paper's conditioning (final touch only, no
context) of the model fit without context, for reference.
"""
from __future__ import annotations

import argparse
import copy
import json
import statistics
import time
import warnings


def run(repeats: int, dataset: str | None = None) -> dict:
    import torch
    torch.set_num_threads(1)
    from tacpromp_torch import TacProMPMixture
    from tacpromp_torch.basis import resample
    from tacpromp_torch.synthetic import multimodal_demos

    if dataset:
        from tacpromp_torch import load_dataset
        demos = load_dataset(dataset).trajectories({"tactile": 15, "hand": 5, "arm": 7})[:60]
    else:
        demos, _, _ = multimodal_demos(20, 3, seed=0)
    demos = resample(demos, 200)
    g = torch.Generator().manual_seed(0)
    pose = torch.randn(60, 3, generator=g, dtype=torch.float64) * torch.tensor([0.03, 0.03, 0.2])
    demos = demos.clone()
    demos[:, :, 20:22] += pose[:, None, :2]
    noise = {"tactile": 1e-2, "hand": 1e-3, "arm": 1e-4}
    ctx_kw = dict(context={"object": 3}, context_noise={"object": [1e-6, 1e-6, 7.6e-5]})

    def timed_fit(**kw):
        times, model = [], None
        for _ in range(repeats):
            model = TacProMPMixture(3, noise=noise, seed=0, **kw)
            t0 = time.perf_counter()
            model.fit(demos, context={"object": pose} if "context" in kw else None)
            times.append(time.perf_counter() - t0)
        return statistics.median(times), model

    out = {"dataset": dataset or "synthetic", "n": 60, "steps": 200, "channels": 27, "num_basis": 50, "components": 3,
           "threads": torch.get_num_threads(), "repeats": repeats}
    out["fit_plain_s"], plain = timed_fit()
    out["em_iterations_plain"] = plain.n_iter_
    out["fit_context_s"], world = timed_fit(**ctx_kw)
    out["em_iterations_context"] = world.n_iter_
    out["fit_object_frame_s"], obj = timed_fit(**ctx_kw, arm_frame="object")
    out["fit_start_object_frame_s"], sobj = timed_fit(**ctx_kw, arm_frame="start_object")
    out["fit_shared_marginal_s"], _ = timed_fit(**ctx_kw, shared_marginal=["object", "arm",
                                                                           "hand"])
    out["fit_ratio_shared_marginal"] = out["fit_shared_marginal_s"] / out["fit_plain_s"]
    indep = copy.copy(sobj)
    indep.independent = ("object", "arm", "hand")
    indep_world = copy.copy(world)
    indep_world.independent = ("object", "arm", "hand")
    out["fit_ratio_context"] = out["fit_context_s"] / out["fit_plain_s"]
    out["fit_ratio_object_frame"] = out["fit_object_frame_s"] / out["fit_plain_s"]

    s, a0, h0 = demos[0, -1, :15], demos[0, 0, 20:], demos[0, 0, 15:20]

    def touch_pose_start(m):
        return m.condition({"tactile": s, "arm": a0, "hand": h0},
                           at={"tactile": -1, "arm": 0, "hand": 0}, context={"object": pose[0]})

    cases = {
        "plain_touch": (plain, lambda m: m.condition({"tactile": s})),
        "context_touch_pose_start": (world, touch_pose_start),
        "object_frame_touch_pose_start": (obj, touch_pose_start),
        "start_object_frame_touch_pose_start": (sobj, touch_pose_start),
        "context_independent_touch_pose_start": (indep_world, touch_pose_start),
        "start_object_frame_independent_touch_pose_start": (indep, touch_pose_start),
    }
    warnings.simplefilter("ignore")
    for name, (model, call) in cases.items():
        for _ in range(10):
            call(model).variance.sum()
        times, cpu = [], []
        for _ in range(200):
            t0, c0 = time.perf_counter(), time.process_time()
            call(model).variance.sum()
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        out[f"condition_{name}_ms"] = statistics.median(times) * 1e3
        out[f"condition_{name}_min_ms"] = min(times) * 1e3
        out[f"condition_{name}_cpu_ms"] = statistics.median(cpu) * 1e3
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", default=None)
    ap.add_argument("--dataset", default=None, help="a recorded dataset to fit on")
    args = ap.parse_args()
    out = run(args.repeats, args.dataset)
    print(f"{out['dataset']}: EM iterations {out['em_iterations_plain']} plain, "
          f"{out['em_iterations_context']} context")
    print(f"fit: plain {out['fit_plain_s']:.2f} s, context {out['fit_context_s']:.2f} s "
          f"({out['fit_ratio_context']:.2f}x), object frame {out['fit_object_frame_s']:.2f} s "
          f"({out['fit_ratio_object_frame']:.2f}x), shared marginal (object, arm, hand) "
          f"{out['fit_shared_marginal_s']:.2f} s ({out['fit_ratio_shared_marginal']:.2f}x)")
    for name in ("plain_touch", "context_touch_pose_start", "object_frame_touch_pose_start",
                 "start_object_frame_touch_pose_start", "context_independent_touch_pose_start",
                 "start_object_frame_independent_touch_pose_start"):
        print(f"condition {name}: median {out[f'condition_{name}_ms']:.2f} ms, min "
              f"{out[f'condition_{name}_min_ms']:.2f} ms, median CPU "
              f"{out[f'condition_{name}_cpu_ms']:.2f} ms")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
