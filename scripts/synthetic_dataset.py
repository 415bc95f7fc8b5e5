"""Write the synthetic multimodal demonstrations (tacpromp_torch/synthetic.py) as a dataset
directory: an example of bringing your own data, and data for runs without the simulator.

    python scripts/synthetic_dataset.py data/synthetic [--per-mode 20] [--modes 3] [--seed 0]
    python train.py data.path=data/synthetic eval.execute=false
"""
import argparse

from tacpromp_torch import Demonstration, save_dataset
from tacpromp_torch.synthetic import multimodal_demos


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("path")
    ap.add_argument("--per-mode", type=int, default=20)
    ap.add_argument("--modes", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    demos, labels, _ = multimodal_demos(args.per_mode, args.modes, seed=args.seed)
    records = [Demonstration({"tactile": d[:, :15].numpy(), "hand": d[:, 15:20].numpy(),
                              "arm_pose": d[:, 20:].numpy()}, int(lab), args.seed)
               for d, lab in zip(demos, labels)]
    path = save_dataset(args.path, records, {"source": "tacpromp_torch.synthetic",
                                             "modes": args.modes, "seed": args.seed})
    print(f"wrote {len(records)} demonstrations to {path}")


if __name__ == "__main__":
    main()
