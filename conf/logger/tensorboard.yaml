# One TensorBoard run per fitted model: run_dir/tensorboard/<model> (save_dir and version are
# set by the fit).
_target_: lightning.pytorch.loggers.TensorBoardLogger
name: tensorboard
