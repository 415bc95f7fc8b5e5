"""Fit a mixture with Lightning DDP on CPU (gloo), for tests/test_distributed.py.

    python tests/scripts/ddp_fit.py OUT.pt [devices]

Lightning's subprocess launcher runs this script once per process; rank 0 saves the fitted
model's state_dict to OUT.pt.
"""
import sys
from pathlib import Path

import lightning as L
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from tacpromp_torch.synthetic import multimodal_demos  # noqa: E402
from tacpromp_torch import TacProMPMixture  # noqa: E402
from tacpromp_torch.lightning import DemoDataModule, EMModule, strategy  # noqa: E402

CONFIG = dict(n_components=4, num_basis=12, num_steps=60, seed=3, n_init=2)


def demos():
    return multimodal_demos(8, 3, seed=5)[0]


def main(out: str, devices: int) -> None:
    torch.set_num_threads(1)
    model = TacProMPMixture(**CONFIG)
    trainer = L.Trainer(accelerator="cpu", devices=devices,
                        strategy=strategy("ddp") if devices > 1 else "auto",
                        max_epochs=model.max_iter + 1, logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False,
                        use_distributed_sampler=False)
    module = EMModule(model)
    trainer.fit(module, datamodule=DemoDataModule(demos(), batch_size=5))
    if trainer.global_rank == 0:
        torch.save({"state_dict": module.model.state_dict(), "n_iter": module.model.n_iter_,
                    "world_size": trainer.world_size}, out)


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 2)
