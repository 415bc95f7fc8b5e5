"""Lightning glue: the EM of ``em.py`` as a LightningModule (one epoch = one EM iteration).

The core EM stays usable without Lightning (``TacProMPMixture.fit``); this wraps it so a fit gets
Lightning's loggers (TensorBoard), checkpoints, resumption and distributed strategies. Each
process runs the E-step on its own shard of demonstrations; the sufficient statistics are summed
across processes before the M-step, so a multi-process fit equals the single-process fit.
"""
from __future__ import annotations

import math

import lightning as L
from lightning.pytorch.strategies import DDPStrategy
import torch
from torch.utils.data import DataLoader, Dataset

from .em import (GMM, best_restart, converged, e_step, m_step, reseed_empty, restarts,
                 sufficient_stats, EMPTY)
from .mixture import TacProMPMixture, as_demo_list


class EMDDPStrategy(DDPStrategy):
    """DDP for the EM fit: processes exchange sufficient statistics, not gradients, so the module
    (which has no trainable parameters) is not wrapped in DistributedDataParallel."""

    def _setup_model(self, model):
        return model


def strategy(name: str):
    """The Lightning strategy for an EM fit: "ddp" becomes :class:`EMDDPStrategy`."""
    return EMDDPStrategy() if name == "ddp" else name


class _Indices(Dataset):
    def __init__(self, indices):
        self.indices = list(indices)

    def __len__(self):
        return len(self.indices)

    def __getitem__(self, i):
        return self.indices[i]


class DemoDataModule(L.LightningDataModule):
    """Serves demonstration indices; each process takes every world_size-th demo (no padding,
    so no demo is counted twice)."""

    def __init__(self, demos, batch_size: int = 64):
        super().__init__()
        self.demos = demos
        self.batch_size = batch_size

    def train_dataloader(self):
        n = len(self.demos)
        rank, world = 0, 1
        if self.trainer is not None:
            rank, world = self.trainer.global_rank, self.trainer.world_size
        return DataLoader(_Indices(range(rank, n, world)), batch_size=self.batch_size,
                          shuffle=False, num_workers=0)


class EMModule(L.LightningModule):
    """Fits ``model`` (a TacProMPMixture or TacProMP) by EM inside ``Trainer.fit``.

    The EM state (restarts x components) lives in buffers, so Lightning checkpoints hold it and
    ``Trainer.fit(..., ckpt_path=...)`` resumes an interrupted fit.
    """

    def __init__(self, model: TacProMPMixture):
        super().__init__()
        self.model = model
        self.automatic_optimization = False
        self.history: list[float] = []

    def setup(self, stage=None):
        model = self.model
        demos = as_demo_list(self.trainer.datamodule.demos, model.num_channels)
        if len(demos) < max(2, model.n_components):
            raise ValueError(f"{len(demos)} demonstrations for {model.n_components} components")
        self._device_dtype = (demos[0].device, demos[0].dtype)
        model.to(dtype=torch.float64)
        _, normalised = model.preprocess(demos, fit=True)
        self.span = model.span(model.weights(normalised))
        self.const = self.span.const
        one = torch.ones(1, self.span.z.shape[0], dtype=self.span.z.dtype)
        if model.n_components == 1:
            n_init, resp = 1, one[..., None]
        else:  # the same starting points as TacProMPMixture.fit
            feats = model.init_features(normalised)
            _, _, resp, n_init = restarts(self.span.z[None], one, model.n_components,
                                          model.n_init, model.seed,
                                          None if feats is None else feats[None])
        self.z = self.span.z[None].expand(n_init, -1, -1).contiguous()
        gmm = self._m_step(*sufficient_stats(self.z, resp))
        self.register_buffer("em_log_weights", gmm.log_weights)
        self.register_buffer("em_means", gmm.means)
        self.register_buffer("em_covs", gmm.covs)
        self.register_buffer("em_prev", torch.full((n_init,), -math.inf, dtype=self.z.dtype))
        self.register_buffer("em_active", torch.ones(n_init, dtype=torch.bool))

    def _m_step(self, nk, sz, szz) -> GMM:
        m = self.model
        n = torch.full((self.z.shape[0],), float(self.z.shape[1]), dtype=self.z.dtype)
        return m_step(nk, sz, szz, n, cov_model=m.covariance, reg=m.reg, kappa=m.shrinkage)

    def configure_optimizers(self):
        return None

    def on_train_epoch_start(self):
        b, n, r = self.z.shape
        d = self.model.n_components
        zeros = lambda *s: torch.zeros(*s, dtype=self.z.dtype)  # noqa: E731
        self._stats = [zeros(b, d), zeros(b, d, r), zeros(b, d, r, r)]
        self._loglik = zeros(b, n)

    def training_step(self, batch, batch_idx):
        idx = batch.cpu()
        z = self.z[:, idx]
        gmm = GMM(self.em_log_weights, self.em_means, self.em_covs)
        resp, loglik = e_step(z, torch.ones(z.shape[:2], dtype=z.dtype), gmm)
        for acc, part in zip(self._stats, sufficient_stats(z, resp)):
            acc += part
        self._loglik[:, idx] = loglik
        return None

    def _sum(self, x):
        if self.trainer.world_size > 1:
            return self.trainer.strategy.reduce(x, reduce_op="sum")
        return x

    def on_train_epoch_end(self):
        nk, sz, szz = (self._sum(s) for s in self._stats)
        loglik = self._sum(self._loglik)
        mean_ll = loglik.mean(-1)
        active = self.em_active.clone()
        empty = nk < EMPTY
        if bool(empty.any()):
            ones = torch.ones_like(loglik)
            nk, sz, szz = reseed_empty(self.z, ones, loglik, nk, sz, szz)
        new = self._m_step(nk, sz, szz)
        for buf, val in ((self.em_log_weights, new.log_weights), (self.em_means, new.means),
                         (self.em_covs, new.covs)):
            buf[active] = val[active]
        current = torch.where(active, mean_ll, self.em_prev)
        done = converged(mean_ll, self.em_prev, self.model.tol) & ~empty.any(-1)
        self.em_active &= ~done
        self.em_prev.copy_(current)
        best = float(current.max()) + self.const
        self.history.append(best)
        self.log("em/log_likelihood", best, prog_bar=True)
        self.log("em/active_restarts", float(self.em_active.sum()))
        if self.model.n_components == 1 or not bool(self.em_active.any()):
            self.trainer.should_stop = True

    def on_train_end(self):
        self.finalize()

    def finalize(self) -> TacProMPMixture:
        """Final E-step, pick the best restart, store the fitted mixture in ``self.model``."""
        gmm = GMM(self.em_log_weights, self.em_means, self.em_covs)
        _, loglik = e_step(self.z, torch.ones(self.z.shape[:2], dtype=self.z.dtype), gmm)
        final = loglik.mean(-1)
        best = int(best_restart(final[None])[0])
        model = self.model
        model._store(self.span, gmm, index=best)
        model.history_ = list(self.history)
        model.n_iter_ = len(self.history)
        model.log_likelihood_ = float(final[best]) + self.const
        device, dtype = self._device_dtype
        model.to(device=device, dtype=dtype)
        return model


def fit_with_lightning(model: TacProMPMixture, demos, trainer: L.Trainer | None = None,
                       ckpt_path: str | None = None, batch_size: int = 64) -> TacProMPMixture:
    """Fit ``model`` on ``demos`` through ``trainer`` (default: a quiet CPU trainer)."""
    if trainer is None:
        trainer = L.Trainer(accelerator="cpu", devices=1, max_epochs=model.max_iter + 1,
                            logger=False, enable_checkpointing=False, enable_progress_bar=False,
                            enable_model_summary=False, use_distributed_sampler=False)
    module = EMModule(model)
    trainer.fit(module, datamodule=DemoDataModule(demos, batch_size), ckpt_path=ckpt_path)
    return module.model
