# Primary config. Experiments live in conf/exp/ and are applied with +exp=NAME.
defaults:
  - scene: hardness
  - model: tacpromp
  - eval: default
  - trainer: default
  - logger: tensorboard
  - callbacks: default
  - optional paper: ${scene}   # the paper's reference numbers for this scene (conf/paper/), if any
  - _self_

seed: 0
threads: 1                # torch threads (small tensor work is fastest single-threaded here)
progress_bar: true        # progress bars of the recording, the LOOCV and the executions
verbose: false            # true: everything on the console (config, per-demo lines, PyBullet, Lightning)
experiment: null          # the name of the results: default the dataset's (data.path), else the scene's
run_dir: null             # default: Hydra's run directory (outputs/DATE/TIME)
resume: false             # reuse the fitted models / Lightning checkpoints found in run_dir
data:
  root: data              # cache of simulated datasets (relative to the launch directory)
  path: null              # a user's own dataset directory (format: tacpromp_torch/data.py)
  test_path: null         # a user's own test dataset (default: the scene's simulated test split;
                          # none with data.path: LOOCV only)
  arm: pose               # pose (position + wxyz quaternion) or joints
  demos_per_interaction: 20
  workers: 2              # simulation processes
  sensor_noise: default   # name of a noise model in sim/tactile.py (zero for tests)
  batch_size: 64          # demonstrations per E-step batch of the Lightning fit
