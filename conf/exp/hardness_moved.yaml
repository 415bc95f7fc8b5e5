# @package _global_
# Paper III-A with the toy moved: every demonstration (train and test) places the toy (and its
# stand) up to 5 cm off its nominal place in x and y and turns it up to 20 deg about the
# vertical, drawn per demonstration (sim/placement.py); the placement as motion capture
# measures it (scene.mocap: 1 mm, 0.5 deg) is recorded in every demo. Beside the paper's rows
# (touch only), the context model conditions on touch + measured placement (tacpromp_context)
# and + the robot's start state (tacpromp_context_start). Outside the training placements:
#   scene.test_placement='{distance: [0.06, 0.10], yaw_deg: [-20, 20]}'
defaults:
  - override /scene: hardness
  - _self_

experiment: hardness_moved
paper: null                    # the paper's numbers are of the fixed scene
scene:
  placement: {x: [-0.05, 0.05], y: [-0.05, 0.05], yaw_deg: [-20, 20]}
model:
  context: {toy: 3}            # the toy's measured planar pose (x, y, yaw)
  frame_context: toy           # arm_frame=object: the frame is the toy's
