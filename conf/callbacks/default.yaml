# Callbacks of every EM fit. The checkpoint's dirpath is set per fit: run_dir/checkpoints/em-<model>.
model_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  save_last: true           # last.ckpt: what resume=true continues from
  save_top_k: 0
