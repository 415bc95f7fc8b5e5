"""Scaling of fit and conditioning with the number of demos N and of channels D.

    nice -n 10 python tests/benchmarks/bench_scale.py     # N in {60, 600, 6000, 10000} x D in {27, 100, 300}
    python tests/benchmarks/bench_scale.py --ns 60,600 --channels 27,100 --components 14
    python tests/benchmarks/bench_scale.py --device cuda --dtype float32   # on a GPU, if present

Each configuration runs in a fresh subprocess (so its peak resident memory is its own), on
random smooth demos (T=200, K=50, float64 unless ``--dtype``, 1 torch thread, ``--device cpu``
unless given; the results file records device, dtype, torch version and the load average).
Demos that would take more than 1 GiB are not held at once: they are generated chunk by chunk
and fit with ``fit_stream`` (``--stream always|never`` overrides; the row's ``fit_path`` says
which). Reports the fit time of a single primitive and of a mixture (``--components``, one EM
start, at most ``--max-iter`` iterations), conditioning on the D_tactile channels of the last step
(mean only and mean + variance of all channels on a new layout, and mean + variance on a layout
conditioned on before), peak RSS, and the growth exponents (slopes of log time against log N
and log D). Times on the CPU are CPU time (``time.process_time``, robust on a shared machine),
minimum over repeats for conditioning; on CUDA synchronised wall time.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import time


class SyntheticChunks:
    """Random smooth demos (a few sinusoids per demo and channel, offsets shared by triples),
    generated chunk by chunk from per-chunk seeds: re-iterable, the same demos however they are
    read (``all()`` stacks them for the in-memory fit)."""

    def __init__(self, n: int, channels: int, steps: int, chunk: int, device: str, dtype):
        self.n, self.channels, self.steps, self.chunk = n, channels, steps, chunk
        self.device, self.dtype = device, dtype

    def _make(self, j: int, size: int):
        import torch
        g = torch.Generator().manual_seed(1000 + j)
        t = torch.linspace(0, 1, self.steps, dtype=torch.float64)
        amp = torch.randn(size, 1, self.channels, generator=g, dtype=torch.float64)
        freq = 1 + 3 * torch.rand(size, 1, self.channels, generator=g, dtype=torch.float64)
        shared = torch.randn(size // 3 + 1, 1, self.channels, generator=g, dtype=torch.float64)
        demos = amp * torch.sin(freq * t[None, :, None] * 3) + \
            0.3 * shared.repeat_interleave(3, 0)[:size]
        return demos.to(device=self.device, dtype=self.dtype)

    def __iter__(self):
        for j, lo in enumerate(range(0, self.n, self.chunk)):
            yield self._make(j, min(self.chunk, self.n - lo))

    def all(self):
        import torch
        return torch.cat(list(self))


def _cpu_wall(fn, sync):
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    sync()
    return out, time.process_time() - c0, time.perf_counter() - t0


def _condition_times(model, s, reps: int, sync) -> dict:
    """min over repeats, CPU ms (wall on CUDA): mean only and mean + variance on a layout not
    conditioned on before (its factorisations dropped each time: 'cold'), and mean + variance
    on a layout conditioned on before ('warm': the variance depends only on the layout)."""
    import torch
    cuda = s.is_cuda
    from collections import OrderedDict
    layouts = model._cached("layouts", OrderedDict)   # the observation layouts kept
    out = {}
    for name, read in (("mean", lambda p: p.mean), ("meanvar", lambda p: p.variance)):
        best = math.inf
        for _ in range(reps):
            layouts.clear()
            _, cpu, wall = _cpu_wall(lambda: read(model.condition({"tactile": s})), sync)
            best = min(best, wall if cuda else cpu)
        out[name] = best * 1e3
    model.condition({"tactile": s}).variance
    for name, read in (("warm_mean", lambda p: p.mean), ("warm", lambda p: p.variance)):
        best = math.inf
        for _ in range(reps):
            _, cpu, wall = _cpu_wall(lambda: read(model.condition({"tactile": s})), sync)
            best = min(best, wall if cuda else cpu)
        out[name] = best * 1e3
    del torch
    return out


def one(n: int, channels: int, components: int, steps: int, basis: int,
        device: str = "cpu", dtype: str = "float64", stream: str = "auto", chunk: int = 500,
        max_iter: int = 50) -> dict:
    import torch
    torch.set_num_threads(1)
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit(f"--device {device}: no CUDA device is available")
    dt = getattr(torch, dtype)
    from tacpromp_torch import TacProMP, TacProMPMixture
    tactile = channels - 12
    layout = {"tactile": tactile, "hand": 5, "arm": 7}
    sync = (lambda: torch.cuda.synchronize()) if device.startswith("cuda") else (lambda: None)
    data = SyntheticChunks(n, channels, steps, chunk, device, dt)
    demo_bytes = n * steps * channels * dt.itemsize
    streamed = stream == "always" or (stream == "auto" and demo_bytes > 2 ** 30)
    demos = None if streamed else data.all()
    out = {"n": n, "channels": channels, "device": device, "dtype": dtype,
           "fit_path": "fit_stream" if streamed else "fit", "demo_gb": demo_bytes / 2 ** 30}
    kw = dict(layout=layout, num_basis=basis, num_steps=steps, orientation=None)

    def fit(model):
        return model.fit_stream(data) if streamed else model.fit(demos)
    single, cpu, wall = _cpu_wall(lambda: fit(TacProMP(**kw)), sync)
    out["fit_single_s"], out["fit_single_wall_s"] = (wall if device != "cpu" else cpu), wall
    mix, cpu, wall = _cpu_wall(lambda: fit(TacProMPMixture(components, **kw, n_init=1,
                                                           max_iter=max_iter)), sync)
    out["fit_mixture_s"], out["fit_mixture_wall_s"] = (wall if device != "cpu" else cpu), wall
    out["em_iterations"] = mix.n_iter_
    out["rank"] = int(mix.factor.shape[1])
    s = next(iter(data))[0, -1, :tactile]
    reps = 20 if channels * basis <= 1500 else 5
    for name, model in (("single", single), ("mixture", mix)):
        t = _condition_times(model, s, reps, sync)
        out[f"condition_{name}_mean_ms"] = t["mean"]
        out[f"condition_{name}_ms"] = t["meanvar"]          # mean + variance, cold layout
        out[f"condition_{name}_warm_ms"] = t["warm"]
        out[f"condition_{name}_warm_mean_ms"] = t["warm_mean"]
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
    ap.add_argument("--ns", default="60,600,6000,10000")
    ap.add_argument("--channels", default="27,100,300")
    ap.add_argument("--components", type=int, default=14)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--basis", type=int, default=50)
    ap.add_argument("--device", default="cpu", help="cpu or cuda[:i]")
    ap.add_argument("--dtype", default="float64", choices=("float32", "float64"))
    ap.add_argument("--stream", default="auto", choices=("auto", "always", "never"),
                    help="fit_stream (chunks of --chunk demos) instead of fit; auto: when the "
                         "demos would take more than 1 GiB")
    ap.add_argument("--chunk", type=int, default=500)
    ap.add_argument("--max-iter", type=int, default=50)
    ap.add_argument("--timeout", type=float, default=3600, help="seconds per configuration")
    ap.add_argument("--json", default="scale.json")
    ap.add_argument("--one", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        n, c = map(int, args.one.split(","))
        print(json.dumps(one(n, c, args.components, args.steps, args.basis, args.device,
                             args.dtype, args.stream, args.chunk, args.max_iter)))
        return
    if args.device.startswith("cuda"):
        import torch
        if not torch.cuda.is_available():
            raise SystemExit(f"--device {args.device}: no CUDA device is available here")
    rows = []
    for n in map(int, args.ns.split(",")):
        for c in map(int, args.channels.split(",")):
            try:
                proc = subprocess.run([sys.executable, __file__, "--one", f"{n},{c}",
                                       "--components", str(args.components), "--steps",
                                       str(args.steps), "--basis", str(args.basis),
                                       "--device", args.device, "--dtype", args.dtype,
                                       "--stream", args.stream, "--chunk", str(args.chunk),
                                       "--max-iter", str(args.max_iter)],
                                      capture_output=True, text=True, timeout=args.timeout)
            except subprocess.TimeoutExpired:
                print(f"N={n} D={c}: did not finish in {args.timeout:.0f} s", file=sys.stderr,
                      flush=True)
                continue
            if proc.returncode != 0:
                print(f"N={n} D={c}: failed\n{proc.stderr[-2000:]}", file=sys.stderr)
                continue
            rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
            r = rows[-1]
            print(f"N={n:5d} D={c:3d} rank={r['rank']:4d} {r['fit_path']:10s} fit single "
                  f"{r['fit_single_s']:7.3f} s  mixture {r['fit_mixture_s']:7.2f} s "
                  f"({r['em_iterations']} it)  condition mean {r['condition_single_mean_ms']:6.2f}"
                  f" / {r['condition_mixture_mean_ms']:6.2f} ms, mean+var "
                  f"{r['condition_single_ms']:6.2f} / {r['condition_mixture_ms']:6.2f} ms  "
                  f"peak {r['peak_rss_mb']:6.0f} MB", flush=True)
    print("\n| N | channels | rank | fit | fit single [s] | fit mixture [s] | condition mean "
          "single / mixture [ms] | condition mean+var single / mixture [ms] | warm mean, "
          "mean+var single [ms] | peak RSS [MB] |\n|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['n']} | {r['channels']} | {r['rank']} | {r['fit_path']} | "
              f"{r['fit_single_s']:.3f} | {r['fit_mixture_s']:.2f} | "
              f"{r['condition_single_mean_ms']:.2f} / {r['condition_mixture_mean_ms']:.2f} | "
              f"{r['condition_single_ms']:.2f} / {r['condition_mixture_ms']:.2f} | "
              f"{r['condition_single_warm_mean_ms']:.2f}, {r['condition_single_warm_ms']:.2f} | "
              f"{r['peak_rss_mb']:.0f} |")
    exps = {}
    for key in ("fit_single_s", "fit_mixture_s", "condition_single_mean_ms",
                "condition_single_ms", "condition_mixture_ms", "peak_rss_mb"):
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
               "timing": "CPU time (process_time), min of repeats" if args.device == "cpu"
               else "wall time, synchronised", "load_average": os.getloadavg(),
               "gpu": torch.cuda.get_device_name() if args.device.startswith("cuda") else None}
        json.dump({"environment": env, "rows": rows, "exponents": exps}, f, indent=2)


if __name__ == "__main__":
    main()
