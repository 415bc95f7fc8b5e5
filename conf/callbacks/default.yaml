# Callbacks of every EM fit. The checkpoint's dirpath is set per fit: run_dir/checkpoints/em-<model>.
model_checkpoint:           # last.ckpt after every EM iteration: what resume=true continues from
  _target_: tacpromp_app.train.IterationCheckpoint
  every_n_epochs: 1         # EM iterations (epochs) between checkpoints; the last one always
