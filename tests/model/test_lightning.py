"""The Lightning module drives the same EM as ``fit``: equal fits, history included."""
from __future__ import annotations

import pytest
import torch

from tacpromp_torch import TacProMPMixture
from tacpromp_torch.synthetic import multimodal_demos

L = pytest.importorskip("lightning")


def _lightning_fit(model, demos, batch_size):
    from tacpromp_torch.lightning import DemoDataModule, EMModule
    trainer = L.Trainer(accelerator="cpu", devices=1, max_epochs=model.max_iter + 1,
                        logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, use_distributed_sampler=False)
    trainer.fit(EMModule(model), datamodule=DemoDataModule(demos, batch_size))
    return model


@pytest.mark.filterwarnings("ignore")
def test_lightning_fit_equals_the_plain_fit():
    demos = multimodal_demos(8, 3, seed=5)[0]
    config = dict(n_components=4, num_basis=12, num_steps=60, seed=3, n_init=2)
    plain = TacProMPMixture(**config).fit(demos)
    whole = _lightning_fit(TacProMPMixture(**config), demos, batch_size=64)   # one batch
    for name, value in plain.state_dict().items():
        assert torch.equal(whole.state_dict()[name], value), name
    assert whole.history_ == plain.history_ and whole.n_iter_ == plain.n_iter_
    assert whole.log_likelihood_ == plain.log_likelihood_
    batched = _lightning_fit(TacProMPMixture(**config), demos, batch_size=5)  # sums of batches
    for name in ("mean", "core", "log_weights"):
        assert torch.allclose(getattr(batched, name), getattr(plain, name), atol=1e-9), name
    assert batched.n_iter_ == plain.n_iter_
    assert batched.history_ == pytest.approx(plain.history_, rel=1e-12)


@pytest.mark.filterwarnings("ignore")
def test_an_interrupted_fit_resumes_from_its_checkpoint(tmp_path):
    from lightning.pytorch.callbacks import ModelCheckpoint
    from tacpromp_torch.lightning import DemoDataModule, EMModule
    demos = multimodal_demos(6, 3, seed=2)[0]
    config = dict(n_components=3, num_basis=10, num_steps=40, seed=1, tol=0.0, max_iter=6)

    def trainer(epochs, **kw):
        return L.Trainer(accelerator="cpu", devices=1, max_epochs=epochs, logger=False,
                         enable_progress_bar=False, enable_model_summary=False,
                         use_distributed_sampler=False, **kw)

    whole = TacProMPMixture(**config).fit(demos)
    checkpoint = ModelCheckpoint(dirpath=str(tmp_path), save_last=True, save_top_k=0)
    trainer(3, callbacks=[checkpoint]).fit(EMModule(TacProMPMixture(**config)),
                                           datamodule=DemoDataModule(demos))
    resumed = TacProMPMixture(**config)
    trainer(config["max_iter"] + 1, callbacks=[ModelCheckpoint(dirpath=str(tmp_path))]).fit(
        EMModule(resumed), datamodule=DemoDataModule(demos), ckpt_path=str(tmp_path / "last.ckpt"))
    assert resumed.n_iter_ == whole.n_iter_ == config["max_iter"]
    assert resumed.history_ == whole.history_
    for name, value in whole.state_dict().items():
        assert torch.equal(resumed.state_dict()[name], value), name
