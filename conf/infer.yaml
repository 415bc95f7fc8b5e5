# python infer.py +exp=hardness checkpoint=outputs/.../tacpromp.ckpt [target.index=3] [execute=true]
defaults:
  - config
  - _self_

checkpoint: ???           # a tacpromp.ckpt (or promp.ckpt) written by train.py
target:
  dataset: null           # a dataset directory (tacpromp_torch/data.py); default: the scene's test split
  index: 0                # which demonstration's final tactile state is the desired response
output: inferred.npz      # relative to the run directory
execute: false            # run the inferred motion in simulation and report ATRE and robot errors
render: false             # save a PNG of the final step and a GIF of the execution
