# python infer.py +exp=hardness checkpoint=outputs/.../tacpromp.ckpt [target.index=3] [execute=true]
defaults:
  - config
  - override hydra/job_logging: stdout   # no infer.log in the launch directory
  - _self_

# The results go next to the checkpoint (tacpromp_app/infer.py: run_dir), not to outputs/DATE/TIME.
hydra:
  run:
    dir: .
  output_subdir: null

checkpoint: ???           # a tacpromp.ckpt (or promp.ckpt) written by train.py
target:
  dataset: null           # a dataset directory (tacpromp_torch/data.py); default: the scene's test split
  index: 0                # which demonstration's final tactile state is the desired response
  object_pose: null       # a context model's object pose [x, y, yaw] (m, rad; or {group: [x, y, yaw]});
                          # null: the target demo's measured placement. The execution puts the object there
  start: none             # demo: also condition on the demo's start state (arm, hand at step 0), executed from it
output: inferred.npz      # relative to the run directory (run_dir; default: infer-<ckpt>-<index>/ beside the checkpoint)
execute: false            # run the inferred motion in simulation and report ATRE and robot errors
render: false             # save a PNG of the final step and a GIF of the execution
