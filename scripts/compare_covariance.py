"""Compare the weight-covariance models of the mixture by LOOCV RMSE (hand + arm trajectories).

    python scripts/compare_covariance.py                       # synthetic multimodal demos
    python scripts/compare_covariance.py --dataset data/hardness-train-XXXX

Prints, for each covariance model, the LOOCV RMSE (mean over held-out demos) for each number of
components, and the time taken. This is how the default (`shrunk`, kappa=4) was chosen.
"""
from __future__ import annotations

import argparse
import time

import torch


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", default=None)
    ap.add_argument("--components", default="1,3,6,10,14")
    ap.add_argument("--num-basis", type=int, default=50)
    args = ap.parse_args()
    torch.set_num_threads(1)
    from tacpromp_torch import load_dataset
    from tacpromp_torch.selection import loocv
    if args.dataset:
        demos = load_dataset(args.dataset).trajectories({"tactile": 15, "hand": 5, "arm": 7})
        source = args.dataset
    else:
        from tacpromp_torch.synthetic import multimodal_demos
        demos = multimodal_demos(20, 3, seed=0)[0]
        source = "synthetic (tacpromp_torch/synthetic.py, 3 modes x 20)"
    ns = [int(x) for x in args.components.split(",")]
    print(f"demos: {len(demos)} from {source}\n")
    print("| covariance | " + " | ".join(f"n={n}" for n in ns) + " | time [s] |")
    print("|---|" + "---|" * (len(ns) + 1))
    for cov, kappa in (("shrunk", 1.0), ("shrunk", 4.0), ("shrunk", 16.0), ("full", 0.0),
                       ("tied", 0.0)):
        t0 = time.perf_counter()
        res = loocv(demos, ns, covariance=cov, shrinkage=kappa, num_basis=args.num_basis,
                    n_init=3).summary()
        label = f"{cov} (kappa={kappa:g})" if cov == "shrunk" else cov
        print(f"| {label} | " + " | ".join(f"{res[n][0]:.4f}" for n in ns) +
              f" | {time.perf_counter() - t0:.1f} |", flush=True)


if __name__ == "__main__":
    main()
