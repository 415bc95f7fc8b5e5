#!/usr/bin/env python
"""Benchmark of the true leave-one-out (``selection.loocv(method="exact")``) and its faster
approximations, and how far the approximations are from it.

    python scripts/bench_loocv.py                      # N=60, T=200, K=50, 1..20 components
    python scripts/bench_loocv.py --methods exact,update,warm --seeds 0,1,2 --compare
    python scripts/bench_loocv.py --workers 2                    # two fold batches at a time

Synthetic multimodal demos (``tacpromp_torch.synthetic.multimodal_demos``, 3 modes), 27 channels,
1 torch thread and 1 worker by default (``--workers``: fold batches run side by side in threads,
``loocv(workers=...)``, exact method only). Prints the wall and CPU time per method (on a shared
machine the CPU time is the one to compare; with several workers, the wall time) and, with
``--compare``, the mean LOOCV RMSE per candidate of every method and its relative difference
from ``exact``.
"""
from __future__ import annotations

import argparse
import time

import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n-per-mode", type=int, default=20)
    ap.add_argument("--max-components", type=int, default=20)
    ap.add_argument("--num-basis", type=int, default=50)
    ap.add_argument("--num-steps", type=int, default=200)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--methods", default="exact")
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--covariance", default="shrunk")
    ap.add_argument("--compare", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from tacpromp_torch.selection import loocv
    from tacpromp_torch.synthetic import multimodal_demos
    ks = list(range(1, args.max_components + 1))
    for seed in map(int, args.seeds.split(",")):
        demos, _, _ = multimodal_demos(args.n_per_mode, 3, seed=seed)
        res = {}
        for method in args.methods.split(","):
            t0, c0 = time.perf_counter(), time.process_time()
            extra = dict(workers=args.workers) if method == "exact" else {}
            res[method] = loocv(demos, ks, num_basis=args.num_basis, num_steps=args.num_steps,
                                method=method, covariance=args.covariance, **extra).summary()
            print(f"seed {seed} {method:7s} N={len(demos)} K={args.num_basis} "
                  f"T={args.num_steps} n=1..{ks[-1]} workers={extra.get('workers', 1)}: "
                  f"{time.perf_counter() - t0:.2f} s wall, "
                  f"{time.process_time() - c0:.2f} s CPU",
                  flush=True)
        if args.compare:
            names = list(res)
            print("n  " + "  ".join(f"{m:>9s}" for m in names) + "  (rel. diff. from exact)")
            for k in ks:
                row = [res[m][k][0] for m in names]
                ref = res.get("exact", res[names[0]])[k][0]
                rel = "  ".join(f"{(v - ref) / ref:+.3f}" for v in row)
                print(f"{k:2d} " + "  ".join(f"{v:9.4f}" for v in row) + "  " + rel)
            for m in names:
                best = min(ks, key=lambda k: res[m][k][0])
                low = min(res[m][k][0] for k in ks)
                pick = min(k for k in ks if res[m][k][0] <= 1.02 * low)
                print(f"{m}: best n={best}, 2% rule n={pick}")


if __name__ == "__main__":
    main()
