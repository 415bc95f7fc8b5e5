"""Lightning glue: the EM of ``em.py`` inside ``Trainer.fit``, one epoch per EM iteration.

The EM itself is :class:`tacpromp_torch.em.EMState`, the object ``TacProMPMixture.fit`` runs in a
plain loop; this module adds what Lightning gives: loggers (TensorBoard), checkpoints,
resumption and distributed strategies. Each process runs the E-step on its own shard of
demonstrations; the sufficient statistics are summed across processes before the M-step, so a
multi-process fit equals the single-process fit.
"""
from __future__ import annotations

import lightning as L
from lightning.pytorch.strategies import DDPStrategy
from torch.utils.data import DataLoader, Dataset

from .em import Statistics
from .mixture import TacProMPMixture


class EMDDPStrategy(DDPStrategy):
    """DDP for the EM fit: processes exchange sufficient statistics, not gradients, so the module
    (which has no trainable parameters) is not wrapped in DistributedDataParallel."""

    def _setup_model(self, model):
        return model


class _Indices(Dataset):
    def __init__(self, indices):
        self.indices = list(indices)

    def __len__(self):
        return len(self.indices)

    def __getitem__(self, i):
        return self.indices[i]


class DemoDataModule(L.LightningDataModule):
    """Serves demonstration indices; each process takes every world_size-th demo (no padding,
    so no demo is counted twice).

    ``demos`` (and their ``context``, for a model with context: as ``model.fit``'s), or
    ``chunks``: demonstrations streamed in chunks, as ``model.fit_stream``'s (e.g. a
    :class:`tacpromp_torch.data.DemoChunks` over a dataset on disk); the fit then never holds
    all trajectories. Each process prepares the fit (scaling, weights, span) on all demos; the
    EM statistics are computed on its shard and summed."""

    def __init__(self, demos=None, batch_size: int = 64, *, context=None, chunks=None):
        super().__init__()
        if (demos is None) == (chunks is None):
            raise ValueError("pass demos or chunks (one of them)")
        if chunks is not None and context is not None:
            raise ValueError("with chunks, give the context in the chunks: (demos, context) "
                             "pairs")
        self.demos, self.context, self.chunks = demos, context, chunks
        self.batch_size = batch_size
        self.num_demos = None if demos is None else len(demos)

    def train_dataloader(self):
        n = self.num_demos
        rank, world = 0, 1
        if self.trainer is not None:
            rank, world = self.trainer.global_rank, self.trainer.world_size
        return DataLoader(_Indices(range(rank, n, world)), batch_size=self.batch_size,
                          shuffle=False, num_workers=0)


class EMModule(L.LightningModule):
    """Fits ``model`` (a TacProMPMixture or TacProMP) by EM inside ``Trainer.fit``.

    ``setup`` prepares the fit (``model.prepare_fit``, ``model.start_em``); every training step
    adds the E-step statistics of one batch of demos; at the end of an epoch they are summed
    across processes and ``EMState.update`` runs the M-step; at the end of training
    ``model.store_fit`` keeps the best restart. The EM state lives in buffers of ``self.em``, so
    Lightning checkpoints hold it and ``Trainer.fit(..., ckpt_path=...)`` resumes a fit.
    """

    def __init__(self, model: TacProMPMixture):
        super().__init__()
        self.model = model
        self.automatic_optimization = False

    def setup(self, stage=None):
        dm = self.trainer.datamodule
        if dm.chunks is not None:
            self.data = self.model.prepare_fit_stream(dm.chunks)
            dm.num_demos = self.data.span.z.shape[0]
        else:
            self.data = self.model.prepare_fit(dm.demos, context=dm.context)
        self.em = self.model.start_em(self.data)

    def configure_optimizers(self):
        return None

    def on_train_epoch_start(self):
        self._stats = self.em.zero_statistics()

    def training_step(self, batch, batch_idx):
        self._stats = self._stats + self.em.statistics(batch.to(self.em.z.device))
        return None

    def _sum(self, stats: Statistics) -> Statistics:
        if self.trainer.world_size == 1:
            return stats
        return stats.map(lambda x: self.trainer.strategy.reduce(x, reduce_op="sum"))

    def on_train_epoch_end(self):
        done = self.em.update(self._sum(self._stats))
        self.log("em/log_likelihood", self.em.best_log_likelihood() + self.data.span.const,
                 prog_bar=True)
        self.log("em/active_restarts", float(self.em.active.sum()))
        if done:
            self.trainer.should_stop = True

    def on_train_end(self):
        self.model.store_fit(self.data, self.em.result())
