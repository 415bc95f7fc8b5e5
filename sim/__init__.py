"""The simulated world: a Panda arm with a five-finger tactile hand (RH8D layout) in PyBullet.

``sim`` knows PyBullet and nothing about ProMPs. Modules:

- :mod:`sim.config`       the typed scene config (:class:`sim.config.SceneConfig`)
- :mod:`sim.robot`        URDF generation (Panda arm + hand) and the actuator coupling
- :mod:`sim.kinematics`   Panda kinematics (pytorch-kinematics, PyBullet) and the waypoint IK
- :mod:`sim.tactile`      fingertip force sensors and their noise models
- :mod:`sim.scenes`       a scene's world: table, stands, objects of primitive parts, robot
- :mod:`sim.demonstrator` scripted demonstrations (in place of the paper's glove teleoperation)
- :mod:`sim.executor`     execution of an arm + hand trajectory, returning the tactile response
- :mod:`sim.blend`        how a motion is connected to where the robot stands (no PyBullet)
- :mod:`sim.render`       PNG / GIF pictures (DIRECT mode, TinyRenderer)
- :mod:`sim.record`       the demonstrations of a dataset split (``generate``)
"""

# The world's version: raised whenever a change to the world changes the demonstrations it
# records for the same scene config and seed, so dataset caches keyed by it are recorded afresh.
# 2: one IK for the demonstrator and the executor.
# 3: the approach continues from the transit's last posture (no arm jump between them); a demo
#    with a fingertip reading that is not touch (sim.tactile) is a failure and is replaced.
WORLD_VERSION = 3
