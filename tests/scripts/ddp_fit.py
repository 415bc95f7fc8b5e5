"""Fit a mixture with Lightning DDP on CPU (gloo), for tests/test_distributed.py.

    python tests/scripts/ddp_fit.py OUT.pt [devices]

Lightning's subprocess launcher runs this script once per process; rank 0 saves the fitted
model's state_dict and its EM record (iterations, history, final log-likelihood) to OUT.pt.
"""
import sys

import lightning as L
import torch

from tacpromp_torch import TacProMPMixture
from tacpromp_torch.lightning import DemoDataModule, EMDDPStrategy, EMModule
from tacpromp_torch.synthetic import multimodal_demos

CONFIG = dict(n_components=4, num_basis=12, num_steps=60, seed=3, n_init=2)


def demos():
    return multimodal_demos(8, 3, seed=5)[0]


def main(out: str, devices: int) -> None:
    torch.set_num_threads(1)
    model = TacProMPMixture(**CONFIG)
    trainer = L.Trainer(accelerator="cpu", devices=devices,
                        strategy=EMDDPStrategy() if devices > 1 else "auto",
                        max_epochs=model.max_iter + 1, logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False,
                        use_distributed_sampler=False)
    module = EMModule(model)
    trainer.fit(module, datamodule=DemoDataModule(demos(), batch_size=5))
    if trainer.global_rank == 0:
        torch.save({"state_dict": model.state_dict(), "n_iter": model.n_iter_,
                    "history": model.history_, "log_likelihood": model.log_likelihood_,
                    "world_size": trainer.world_size}, out)


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 2)
