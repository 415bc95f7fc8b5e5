# Table II of the paper (experiment III-B): mean and 2 sigma of each measure (the paper gives no
# Delta_s for ProMPs).
promp:
  arm_position_cm: [32.27, 15.59]
  arm_orientation: [0.31, 0.12]
  hand_rad: [2.33, 1.69]
  tactile_N: null
tacpromp:
  arm_position_cm: [4.90, 3.40]
  arm_orientation: [0.10, 0.03]
  hand_rad: [1.3, 1.15]
  tactile_N: [1.295, 0.784]
