"""Scaling of fit and conditioning with the number of demos N and of channels D.

    python tests/benchmarks/bench_scale.py                  # N in {60, 600, 6000}, D in {27, 100, 300}
    python tests/benchmarks/bench_scale.py --ns 60,600 --channels 27,100 --components 14

    python tests/benchmarks/bench_scale.py --device cuda --dtype float32   # on a GPU, if present

Each configuration runs in a fresh subprocess (so its peak resident memory is its own), on
random smooth demos (T=200, K=50, float64 unless ``--dtype``, 1 torch thread, ``--device cpu``
unless given; the results file records device, dtype and torch version). Reports the fit time of a single
primitive and of a mixture, the latency of one conditioning on the D_tactile channels of the last
step (posterior mean and variance of all channels), peak RSS, and the growth exponents (slopes of
log time against log N and log D).
"""
from __future__ import annotations

import argparse
import json
import math
import resource
import subprocess
import sys
import time


def _sync(device: str) -> None:
    import torch
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def one(n: int, channels: int, components: int, steps: int, basis: int,
        device: str = "cpu", dtype: str = "float64") -> dict:
    import torch
    torch.set_num_threads(1)
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit(f"--device {device}: no CUDA device is available")
    dt = getattr(torch, dtype)
    from tacpromp_torch import TacProMP, TacProMPMixture
    tactile = channels - 12
    layout = {"tactile": tactile, "hand": 5, "arm": 7}
    g = torch.Generator().manual_seed(0)
    t = torch.linspace(0, 1, steps, dtype=torch.float64)
    # smooth random trajectories: a few random sinusoids per demo and channel
    amp = torch.randn(n, 1, channels, generator=g, dtype=torch.float64)
    freq = 1 + 3 * torch.rand(n, 1, channels, generator=g, dtype=torch.float64)
    demos = amp * torch.sin(freq * t[None, :, None] * 3) + \
        0.3 * torch.randn(n // 3 + 1, 1, channels, generator=g, dtype=torch.float64).repeat(3, 1, 1)[:n]
    demos = demos.to(device=device, dtype=dt)
    out = {"n": n, "channels": channels, "device": device, "dtype": dtype}
    kw = dict(layout=layout, num_basis=basis, num_steps=steps, orientation=None)
    t0 = time.perf_counter()
    single = TacProMP(**kw).fit(demos)               # a model follows its demos' device and dtype
    _sync(device)
    out["fit_single_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    mix = TacProMPMixture(components, **kw, n_init=1, max_iter=50)
    mix.fit(demos)
    _sync(device)
    out["fit_mixture_s"] = time.perf_counter() - t0
    out["em_iterations"] = mix.n_iter_
    out["rank"] = int(mix.factor.shape[1])
    s = demos[0, -1, :tactile]
    for name, model in (("single", single), ("mixture", mix)):
        post = model.condition({"tactile": s})
        post.variance.sum()
        reps = 20
        t0 = time.perf_counter()
        for _ in range(reps):
            post = model.condition({"tactile": s})
        _sync(device)
        out[f"condition_{name}_ms"] = (time.perf_counter() - t0) / reps * 1e3
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if device.startswith("cuda"):
        out["peak_gpu_mb"] = torch.cuda.max_memory_allocated() / 2 ** 20
    return out


def slope(xs, ys) -> float:
    lx, ly = [math.log(x) for x in xs], [math.log(y) for y in ys]
    mx, my = sum(lx) / len(lx), sum(ly) / len(ly)
    return sum((a - mx) * (b - my) for a, b in zip(lx, ly)) / sum((a - mx) ** 2 for a in lx)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--ns", default="60,600,6000")
    ap.add_argument("--channels", default="27,100,300")
    ap.add_argument("--components", type=int, default=14)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--basis", type=int, default=50)
    ap.add_argument("--device", default="cpu", help="cpu or cuda[:i]")
    ap.add_argument("--dtype", default="float64", choices=("float32", "float64"))
    ap.add_argument("--json", default="scale.json")
    ap.add_argument("--one", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        n, c = map(int, args.one.split(","))
        print(json.dumps(one(n, c, args.components, args.steps, args.basis, args.device,
                             args.dtype)))
        return
    if args.device.startswith("cuda"):
        import torch
        if not torch.cuda.is_available():
            raise SystemExit(f"--device {args.device}: no CUDA device is available here")
    rows = []
    for n in map(int, args.ns.split(",")):
        for c in map(int, args.channels.split(",")):
            proc = subprocess.run([sys.executable, __file__, "--one", f"{n},{c}",
                                   "--components", str(args.components), "--steps",
                                   str(args.steps), "--basis", str(args.basis),
                                   "--device", args.device, "--dtype", args.dtype],
                                  capture_output=True, text=True)
            if proc.returncode != 0:
                print(f"N={n} D={c}: failed\n{proc.stderr[-2000:]}", file=sys.stderr)
                continue
            rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
            r = rows[-1]
            print(f"N={n:5d} D={c:3d} rank={r['rank']:4d}  fit single {r['fit_single_s']:7.3f} s"
                  f"  mixture {r['fit_mixture_s']:7.2f} s ({r['em_iterations']} it)  condition "
                  f"{r['condition_single_ms']:6.2f} / {r['condition_mixture_ms']:6.2f} ms  "
                  f"peak {r['peak_rss_mb']:6.0f} MB", flush=True)
    print("\n| N | channels | rank | fit single [s] | fit mixture [s] | condition single [ms] |"
          " condition mixture [ms] | peak RSS [MB] |\n|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['n']} | {r['channels']} | {r['rank']} | {r['fit_single_s']:.3f} | "
              f"{r['fit_mixture_s']:.2f} | {r['condition_single_ms']:.2f} | "
              f"{r['condition_mixture_ms']:.2f} | {r['peak_rss_mb']:.0f} |")
    exps = {}
    for key in ("fit_single_s", "fit_mixture_s", "condition_single_ms", "peak_rss_mb"):
        for axis, other in (("n", "channels"), ("channels", "n")):
            vals = {}
            for r in rows:
                vals.setdefault(r[other], []).append((r[axis], r[key]))
            slopes = [slope(*zip(*v)) for v in vals.values() if len(v) > 1]
            if slopes:
                exps[f"{key} vs {axis}"] = sum(slopes) / len(slopes)
    print("\ngrowth exponents (mean log-log slope):")
    for k, v in exps.items():
        print(f"  {k}: {v:.2f}")
    with open(args.json, "w") as f:
        import platform
        import torch
        env = {"device": args.device, "dtype": args.dtype, "torch": torch.__version__,
               "cpu": platform.processor() or platform.machine(), "threads": 1,
               "gpu": torch.cuda.get_device_name() if args.device.startswith("cuda") else None}
        json.dump({"environment": env, "rows": rows, "exponents": exps}, f, indent=2)


if __name__ == "__main__":
    main()
