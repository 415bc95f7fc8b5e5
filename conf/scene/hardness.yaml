# Paper III-A: one toy of non-uniform hardness (hard bottom, soft top) on a table, three
# interactions. The shared settings: base.yaml.
defaults:
  - base
  - _self_

name: hardness

# The toy: a hard tapered body of elliptic section (where the grasp lands, along the body and
# around it, changes the finger closure and the contact directions) carrying a soft tapered arm
# on top, lying along the object's +x axis (its section flattened too: aspect = y/x radius;
# for a horizontal part y/z).
# Like the real toy, the hard body is irregular, not rotationally symmetric: its section is
# D-shaped, cut flat on the +x side at flat_x x the radius, and it leans towards +x (its top
# lean_x [m] off the axis). The left and right grasps, 180 deg apart about the vertical axis,
# thus press on differently shaped and inclined surfaces and feel different.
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
