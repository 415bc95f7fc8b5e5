# Paper III-B: four everyday objects at distinct places on a table, eight grasps (two per
# object, differing in approach and finger pattern). The shared settings: base.yaml.
defaults:
  - base
  - _self_

name: multi_object

# Every object stands on a stand (the Panda's wrist keeps clear of the table in side grasps).
objects:
  # Sizes differ as real objects do (a thick bottle, a wide carton, a thin bar): the fingers
  # close to different angles and touch with different parts of the fingertip; the carton is
  # squeezable and the mug's grip rubber (soft parts read lower, as in the hardness scene).
  - name: bottle              # a thick bottle: body and a neck
    position: [0.45, 0.25]
    pedestal: {size: [0.08, 0.08, 0.12]}
    mass: 1.5
    friction: 1.0
    parts:
      - {name: body, shape: frustum, radius_bottom: 0.031, radius_top: 0.028, height: 0.13,
         rgba: [0.15, 0.6, 0.3, 1.0]}
      - {name: neck, shape: frustum, radius_bottom: 0.014, radius_top: 0.01, height: 0.04,
         rgba: [0.9, 0.9, 0.9, 1.0]}
  - name: carton              # a wide squeezable carton with chamfered edges (an octagonal prism,
                              # 1.5x as deep across the fingers), on a rigid bottom plate
    position: [0.65, 0.05]
    pedestal: {size: [0.08, 0.08, 0.12]}
    mass: 2.0
    friction: 1.0
    parts:
      - {name: base, shape: box, size: [0.042, 0.064, 0.006], mass: 0.1, rgba: [0.9, 0.5, 0.1, 1.0]}
      - {name: box, shape: frustum, sides: 8, radius_bottom: 0.022, radius_top: 0.022, height: 0.13,
         aspect: 1.5, stiffness: 800, damping: 40, rgba: [0.9, 0.5, 0.1, 1.0]}
  - name: mug                 # a mug with a horizontal rubber grip on top, turned to the robot
    position: [0.45, -0.15]
    yaw_deg: 180
    pedestal: {size: [0.08, 0.08, 0.12]}
    mass: 1.5
    friction: 1.0
    parts:
      - {name: cup, shape: cylinder, radius: 0.021, height: 0.12, rgba: [0.8, 0.2, 0.2, 1.0]}
      - {name: grip, shape: frustum, axis: x, radius_bottom: 0.019, radius_top: 0.017,
         height: 0.075, mass: 0.05, stiffness: 1500, damping: 50, rgba: [0.2, 0.2, 0.2, 1.0]}
  - name: bar                 # a heavy, thin and long hexagonal bar lying across a narrow stand
    position: [0.6, -0.35]
    pedestal: {size: [0.03, 0.06, 0.06]}
    mass: 3.0
    friction: 1.0
    parts:
      - {name: bar, shape: frustum, axis: x, sides: 6, radius_bottom: 0.014, radius_top: 0.014,
         height: 0.24, rgba: [0.55, 0.35, 0.75, 1.0]}

success:
  max_displacement: 0.04          # [m] free-standing objects (the toy is clamped)

# Each interaction: the part grasped, the palm's axes in the object frame at the nominal grasp
# (x_p: back of the palm; the grasping side is -x_p; z_p: across the palm, index side), the
# grasp centre in the palm frame, the variations drawn per demo, and the hand pattern
# (final actuator commands [rad], drawn in the ranges; 0 = finger left open).
interactions:
  # bottle: five fingers from the front; three fingers from the left high on the body
  - name: bottle_front_5
    object: bottle
    part: body
    palm_x: [-1.0, 0.0, 0.0]
    palm_z: [0.0, 0.0, 1.0]
    grasp_centre: [-0.044, 0.07, 0.0]     # the thick body stands farther from the palm
    along: [-0.01, 0.01]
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
  - name: bottle_left_3
    object: bottle
    part: body
    palm_x: [0.0, 1.0, 0.0]
    palm_z: [0.0, 0.0, -1.0]
    grasp_centre: [-0.044, 0.07, 0.025]
    along: [0.022, 0.03]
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
      ring_little_flexion: [0.0, 0.0]
  # carton: from the front, five fingers around it or three fingers high on it
  - name: carton_front_5
    object: carton
    part: box
    palm_x: [-1.0, 0.0, 0.0]
    palm_z: [0.0, 0.0, 1.0]
    grasp_centre: [-0.036, 0.07, 0.0]
    along: [-0.01, 0.01]
    shift: [-0.004, 0.004]
    depth: [-0.003, 0.003]
    yaw: 10
    tilt: 5
    standoff: [0.10, 0.14]
    preshape: [0.0, 0.785, 0.0, 0.0, 0.0]
    close:
      thumb_flexion: [0.6, 0.8]
      thumb_abduction: [0.8, 1.0]       # the thumb opposed more, around the wide face
      index_flexion: [1.2, 1.5]
      middle_flexion: [1.2, 1.5]
      ring_little_flexion: [1.2, 1.5]
  - name: carton_front_3
    object: carton
    part: box
    palm_x: [-0.924, 0.383, 0.0]   # from the front-right, onto a chamfer (22.5 deg)
    palm_z: [0.0, 0.0, -1.0]
    grasp_centre: [-0.036, 0.07, 0.025]
    along: [0.022, 0.03]
    shift: [-0.004, 0.004]
    depth: [-0.003, 0.003]
    yaw: 6
    tilt: 5
    standoff: [0.10, 0.14]
    preshape: [0.0, 0.785, 0.0, 0.0, 0.0]
    close:
      thumb_flexion: [0.6, 0.8]
      thumb_abduction: [0.5, 0.7]
      index_flexion: [1.2, 1.5]
      middle_flexion: [1.2, 1.5]
      ring_little_flexion: [0.0, 0.0]
  # mug: five fingers on the cup from the right; three fingers on the grip from the top
  - name: mug_right_5
    object: mug
    part: cup
    palm_x: [0.0, 1.0, 0.0]     # object frame (turned 180 deg): from the right
    palm_z: [0.0, 0.0, -1.0]    # index down: the fingers point back at the robot
    grasp_centre: [-0.036, 0.07, 0.0]
    along: [-0.01, 0.01]
    shift: [-0.004, 0.004]
    depth: [-0.003, 0.003]
    yaw: 15
    tilt: 5
    standoff: [0.10, 0.14]
    preshape: [0.0, 0.785, 0.0, 0.0, 0.0]
    close:
      thumb_flexion: [0.6, 0.8]
      thumb_abduction: [0.65, 0.78]     # the thumb opposed more on the narrow cup
      index_flexion: [1.2, 1.5]
      middle_flexion: [1.2, 1.5]
      ring_little_flexion: [1.2, 1.5]
  - name: mug_top_3
    object: mug
    part: grip
    palm_x: [0.0, 0.0, 1.0]
    palm_z: [1.0, 0.0, 0.0]
    grasp_centre: [-0.036, 0.07, 0.025]
    along: [0.002, 0.014]
    shift: [-0.004, 0.004]
    depth: [-0.003, 0.003]
    yaw: 10
    tilt: 5
    standoff: [0.10, 0.14]
    preshape: [0.0, 0.785, 0.0, 0.0, 0.0]
    close:
      thumb_flexion: [0.3, 0.6]
      thumb_abduction: [0.5, 0.7]
      index_flexion: [0.9, 1.1]         # a light squeeze of the rubber grip
      middle_flexion: [0.9, 1.1]
      ring_little_flexion: [0.0, 0.0]
  # bar: from the top, five fingers on its far half or three fingers at its near end
  - name: bar_top_5
    object: bar
    part: bar
    palm_x: [0.0, 0.0, 1.0]
    palm_z: [-1.0, 0.0, 0.0]
    grasp_centre: [-0.032, 0.07, 0.0]     # the thin bar lies closer to the palm
    along: [0.062, 0.07]              # on the longer bar, clear of its stand
    shift: [-0.004, 0.004]
    depth: [-0.003, 0.003]
    yaw: 10
    tilt: 5
    standoff: [0.10, 0.14]
    preshape: [0.0, 0.785, 0.0, 0.0, 0.0]
    close:
      thumb_flexion: [0.6, 0.8]
      thumb_abduction: [0.5, 0.7]
      index_flexion: [1.2, 1.5]
      middle_flexion: [1.2, 1.5]
      ring_little_flexion: [1.2, 1.5]
  - name: bar_end_3
    object: bar
    part: bar
    palm_x: [0.0, 0.0, 1.0]
    palm_z: [1.0, 0.0, 0.0]
    grasp_centre: [-0.032, 0.07, 0.025]
    along: [-0.102, -0.096]
    shift: [-0.004, 0.004]
    depth: [-0.003, 0.003]
    yaw: 8
    tilt: 5
    standoff: [0.10, 0.14]
    preshape: [0.0, 0.785, 0.0, 0.0, 0.0]
    close:
      thumb_flexion: [0.6, 0.8]
      thumb_abduction: [0.5, 0.7]
      index_flexion: [1.2, 1.5]
      middle_flexion: [1.2, 1.5]
      ring_little_flexion: [0.0, 0.0]
