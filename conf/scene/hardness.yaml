# Paper III-A: one toy of non-uniform hardness (hard bottom, soft top) on a table, three
# interactions. Lengths in metres, angles in degrees unless named _rad, stiffness in N/m.
name: hardness
n_test: 10                      # new demonstrations for the test split (interactions drawn at random)

physics:
  rate_hz: 480                  # NOTES.md: 480 Hz held grasps reliably, 240 Hz sometimes dropped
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

# The toy: a hard tapered body of elliptic section (where the grasp lands, along the body and
# around it, changes the finger closure and the contact directions) carrying a soft tapered arm
# on top, lying along the object's +x axis (its section flattened too: aspect = y/x radius;
# for a horizontal part y/z).
# Like the real toy, the hard body is irregular, not rotationally symmetric: its section is
# D-shaped, cut flat on the +x side at flat_x x the radius, and it leans towards +x (its top
# lean_x [m] off the axis). The left and right grasps, 180 deg apart about the vertical axis,
# thus press on differently shaped and inclined surfaces and feel different (issue 3).
objects:
  - name: toy
    position: [0.5, 0.0]        # bottom centre, on a stand on the table
    pedestal: {size: [0.08, 0.08, 0.12]}
    fixed: true                 # clamped to its stand (the grasps do not lift it)
    mass: 2.0
    friction: 1.0
    parts:
      - {name: hard, shape: frustum, radius_bottom: 0.027, radius_top: 0.015, height: 0.16, aspect: 0.7,
         flat_x: 0.15, lean_x: 0.01, rgba: [0.2, 0.35, 0.8, 1.0]}
      - {name: soft, shape: frustum, axis: x, radius_bottom: 0.02, radius_top: 0.016,
         height: 0.075, mass: 0.05, stiffness: 300, damping: 40, rgba: [0.95, 0.75, 0.2, 1.0]}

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

# Each interaction: the part grasped, the palm's axes in the object frame at the nominal grasp
# (x_p: back of the palm; the grasping side is -x_p; z_p: across the palm, index side), the
# grasp centre in the palm frame, the variations drawn per demo, and the hand pattern
# (final actuator commands [rad], drawn in the ranges; 0 = finger left open).
interactions:
  - name: left_hard
    object: toy
    part: hard
    palm_x: [0.0, 1.0, 0.0]     # from the left (+y side), palm facing -y
    palm_z: [0.0, 0.0, 1.0]     # index finger up
    grasp_centre: [-0.036, 0.07, 0.0]
    along: [-0.02, 0.02]        # grasp point along the part's axis, from its middle
    shift: [-0.004, 0.004]      # grasp centre shift along the fingers (palm y)
    depth: [-0.003, 0.003]      # grasp centre shift along the palm normal
    yaw: 15                     # +- rotation of the approach about the object's vertical axis
    tilt: 5                     # +- tilt of the palm
    standoff: [0.10, 0.14]      # pre-grasp distance along the palm normal
    preshape: [0.0, 0.785, 0.0, 0.0, 0.0]
    close:
      thumb_flexion: [0.6, 0.8]
      thumb_abduction: [0.5, 0.7]
      index_flexion: [1.2, 1.5]
      middle_flexion: [1.2, 1.5]
      ring_little_flexion: [1.2, 1.5]
  - name: right_hard
    object: toy
    part: hard
    palm_x: [0.0, -1.0, 0.0]    # from the right (-y side), palm facing +y
    palm_z: [0.0, 0.0, 1.0]
    grasp_centre: [-0.036, 0.07, 0.0]
    along: [-0.02, 0.02]
    shift: [-0.004, 0.004]
    depth: [-0.003, 0.003]
    yaw: 15
    tilt: 5
    standoff: [0.10, 0.14]
    preshape: [0.0, 0.785, 0.0, 0.0, 0.0]
    close:
      thumb_flexion: [0.6, 0.8]
      thumb_abduction: [0.5, 0.7]
      index_flexion: [1.2, 1.5]
      middle_flexion: [1.2, 1.5]
      ring_little_flexion: [1.2, 1.5]
  - name: top_soft
    object: toy
    part: soft
    palm_x: [0.0, 0.0, 1.0]     # from the top, palm facing down
    palm_z: [1.0, 0.0, 0.0]     # index finger towards the arm's free end
    grasp_centre: [-0.036, 0.07, 0.025]   # between index and middle: ring and little miss the arm
    along: [0.002, 0.014]
    shift: [-0.004, 0.004]
    depth: [-0.003, 0.003]
    yaw: 10
    tilt: 5
    standoff: [0.10, 0.14]
    preshape: [0.0, 0.785, 0.0, 0.0, 0.0]
    close:
      thumb_flexion: [0.3, 0.5]
      thumb_abduction: [0.5, 0.7]
      index_flexion: [0.9, 1.15]
      middle_flexion: [0.9, 1.15]
      ring_little_flexion: [0.0, 0.0]
