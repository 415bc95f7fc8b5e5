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
  frame_context: toy           # arm_frame=object / start_object: the frame is the toy's
  # Chosen on splits of the TRAIN demos (tests/benchmarks/context_split.py, docs/results.md "Moved
  # objects"): the placement and the start state are drawn independently of the interaction,
  # so they do not choose it (eq. 10 on the touch), they only condition the motion; the arm
  # is modelled in the frame blending from the robot's start to the toy.
  arm_frame: start_object
  independent: [toy, arm, hand]
eval:
  # every row's commanded transit checked against the objects (where motion capture has them)
  # and lifted clear where it hits one (sim.executor.execute(guard=True)); the default of the
  # moved scenes since 2026-12-22 #13, by a rule written before its fresh-seed runs
  # (docs/results.md, *The transit guard on the moved scenes*); the fixed scenes keep it off
  transit_guard: true
