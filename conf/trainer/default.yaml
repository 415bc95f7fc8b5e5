# Lightning Trainer of the EM fits (one epoch = one EM iteration; max_epochs = model.max_iter + 1
# is set by the fit). Logger and callbacks: conf/logger/, conf/callbacks/.
_target_: lightning.Trainer
accelerator: cpu
devices: 1
strategy: auto
enable_progress_bar: ${progress_bar}
enable_model_summary: false
use_distributed_sampler: false   # DemoDataModule shards the demos itself
log_every_n_steps: 1
num_sanity_val_steps: 0
plugins:                         # checkpoints written beside their place and moved there
  - _target_: tacpromp_app.train.AtomicCheckpointIO
