# Table I of the paper (experiment III-A): mean and 2 sigma of each measure.
promp:
  arm_position_cm: [7.38, 4.69]
  arm_orientation: [0.27, 0.19]
  hand_rad: [1.44, 0.53]
  tactile_N: [1.622, 1.669]
tacpromp:
  arm_position_cm: [2.97, 1.46]
  arm_orientation: [0.13, 0.09]
  hand_rad: [1.35, 0.58]
  tactile_N: [0.806, 0.386]
