# What the paper's scenes share: the physics, the hand, the table, the initial-pose ranges
# (paper Appendix C), the phase lengths and the success thresholds. A scene file lists `base`
# first in its defaults and overrides what differs. Lengths in metres, angles in degrees unless
# named _rad, stiffness in N/m. The keys and their meaning: sim/config.py.
n_test: 10                      # new demonstrations for the test split (interactions drawn at random)

physics:
  rate_hz: 480                  # 480 Hz holds grasps reliably (240 Hz sometimes dropped them)
  substeps: 8                   # physics steps per recorded step -> 60 recorded steps per second
  solver_iterations: 50
  gravity: -9.81

hand:
  max_torque: 0.3               # [Nm] per finger joint motor (the force limit of the position control)
  thumb_factor: 1.5             # the thumb's motors are this much stronger
  pad_friction: 0.5             # lower friction: the final grasp state depends less on its history

table:
  centre: [0.55, 0.0]
  half_extents: [0.25, 0.45, 0.1]   # top at z = 0.2

# Random initial pose, paper Appendix C (position [m]; quaternion components, normalised after
# drawing). Poses the IK cannot reach, or too close to the scene, are drawn again.
initial_pose:
  x: [0.0, 0.3]
  y: [0.0, 0.3]
  z: [0.4, 0.75]
  qw: [-0.25, 0.5]
  qx: [-1.0, 0.75]
  qy: [0.0, 0.5]
  qz: [-1.0, 0.75]
  hand: [0.0, 0.15]             # every actuator starts in [lo, hi] x its range (a relaxed hand)

# Recorded steps of each phase (drawn uniformly per demo): transit to the pre-grasp pose,
# approach, closing the hand, holding. Total 145-240 steps.
timing:
  transit: [60, 100]
  approach: [30, 50]
  close: [25, 40]
  hold: [30, 50]
path_bump: 0.06                 # max sideways excursion of the transit path [m] (path variation)
path_lift: 0.1                  # the transit arcs this much over the straight line [m]
turn_share: 0.7                 # the transit's orientation change is done in this share of it

success:                        # a grasp failed if the object moved or the fingertips lost it
  max_displacement: 0.03
  max_tilt_deg: 20
  min_finger_force: 0.15        # [N] for every finger of the interaction's pattern

# Objects moved from their nominal poses (sim/placement.py): offsets x, y [m], yaw_deg [deg]
# drawn uniformly per demonstration in [lo, hi] (or `distance: [lo, hi]` [m] in a random
# direction instead of x and y), collision-free between objects. null: the paper's fixed scene.
# test_placement: the test split's (null: the same as placement). The placement as motion
# capture measures it (mocap noise, standard deviations) is recorded in every demo as context.
placement: null
test_placement: null
mocap:
  position: 0.001               # [m] on x and y
  yaw_deg: 0.5
