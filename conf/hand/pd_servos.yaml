# @package scene.hand
# Opt-in finger actuation and skin (docs/sim.md, "Torque-controlled PD servos"): every
# actuator a PD spring on its angle up to a stall torque, the gear train's reflected inertia,
# silicone fingertip pads and a rubber skin on the phalanges. Not the default world: with it
# the LOOCV rule picks fewer components than interactions (1 on hardness, 5 on multi_object).
#   python train.py +exp=hardness +hand=pd_servos model.n_components=3
actuator_torque: 1.0       # [Nm] stall torque per actuator (between Dynamixel XL330 and XL430)
servo_stiffness: 1.0       # [Nm/rad] below stall: the squeeze is K x the closure beyond contact
servo_damping: 0.03        # [Nm s/rad] about critical with the armature
finger_armature: 1.0e-4    # [kg m^2] reflected inertia added to every finger link
pad_stiffness: 3000.0      # [N/m] silicone pad, ~1 mm at 3 N
pad_damping: 20.0          # [N s/m]
phalanx_stiffness: 20000.0 # [N/m] a thin rubber skin: the force a finger shares over its links
phalanx_damping: 50.0      # [N s/m]
