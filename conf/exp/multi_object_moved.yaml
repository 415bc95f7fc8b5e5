# @package _global_
# Paper III-B with the objects moved: in every demonstration (train and test) each of the four
# objects (with its stand) is placed up to 5 cm off its nominal place in x and y and turned up
# to 20 deg, drawn per demonstration, no two objects or stands within 1 cm (sim/placement.py).
# The context is the measured placement of all four objects (12 values: which object a grasp
# is for is the touch's to tell, not the context's).
defaults:
  - override /scene: multi_object
  - _self_

experiment: multi_object_moved
paper: null
scene:
  placement: {x: [-0.05, 0.05], y: [-0.05, 0.05], yaw_deg: [-20, 20]}
model:
  context: {bottle: 3, carton: 3, mug: 3, bar: 3}
  frame_context: [bottle, carton, mug, bar]   # arm_frame=object: each component's own object
  # Chosen on splits of the TRAIN demos (tests/benchmarks/context_split.py, docs/results.md "Moved
  # objects"): the placements and the start state do not choose the interaction (eq. 10 on the
  # touch), they only condition the motion; each component's arm in its object's frame (both
  # before any test run); 12 components: the lowest grasp error on the train split among
  # 7, 8, 10, 12, 14 and 16 (swept after the test runs of 7 and 8, which are in docs/results.md).
  n_components: 12
  arm_frame: object
  independent: [bottle, carton, mug, bar, arm, hand]
eval:
  loocv: {enabled: false}      # the number of components is given (above)
  # every row's commanded transit checked against the objects (where motion capture has them)
  # and lifted clear where it hits one (sim.executor.execute(guard=True)); the default of the
  # moved scenes since 2026-12-22 #13, by a rule written before its fresh-seed runs
  # (docs/results.md, *The transit guard on the moved scenes*); the fixed scenes keep it off
  transit_guard: true
