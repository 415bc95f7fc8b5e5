"""The robot: pybullet_data's Franka Panda arm (gripper removed) with a five-finger hand on the flange.

The hand is built from boxes on the kinematic figures of the Seed Robotics RH8D right hand
(``assets/rh8d_kinematics.yaml``, re-typed from seedrobotics/ros2_robothands, package
seed_rh8d_description; MIT licence, (c) Nicolas Frick 2020-24 and Seed Robotics): joint frames,
limits and the multipliers that couple its 16 finger joints to 5 actuators. The generated URDF
carries the same attribution.

Mount: an L-shaped adapter turns the palm to face along the flange's z axis (the hand grasps
along the flange axis, like the Panda's own gripper); the flange axis meets the palm 7 cm from
the wrist. Each finger ends in a small "pad" link fixed to the distal phalanx at the RH8D
fingertip frame; the force/torque sensor of that fixed joint is the fingertip's 3-D force sensor
(see :mod:`sim.tactile`). Only pads collide at the fingertips, so every fingertip contact is felt.

PyBullet ignores ``<mimic>``; the coupling is done on the controller side: every finger joint has
its own position motor whose target is multiplier x actuator command.
"""
from __future__ import annotations

import hashlib
import math
import os
import re
import tempfile
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import yaml

from tacpromp_torch.orientation import matrix_to_rpy

ASSETS = Path(__file__).parent / "assets"
KINEMATICS_YAML = ASSETS / "rh8d_kinematics.yaml"

ARM_JOINTS = [f"panda_joint{i}" for i in range(1, 8)]
FLANGE_LINK = "panda_link8"
ACTUATORS = ["thumb_flexion", "thumb_abduction", "index_flexion", "middle_flexion",
             "ring_little_flexion"]
FINGERS = ["thumb", "index", "middle", "ring", "little"]
# the joint whose measured angle reports each actuator's position (its multiplier is 1)
ACTUATOR_SENSE_JOINT = {"thumb_flexion": "thumb_proximal", "thumb_abduction": "thumb_abduction",
                        "index_flexion": "index_proximal", "middle_flexion": "middle_proximal",
                        "ring_little_flexion": "ring_proximal"}
# Panda rest posture used to seed IK and to park the arm
ARM_HOME = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785])
# where the arm waits while the world is built: turned away from the table
ARM_PARK = np.array([-1.57, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785])

MOUNT_OFFSET = 0.035          # flange plane -> palm frame along the flange z axis [m]
MOUNT_AXIS_Y = 0.07           # where the flange axis meets the palm, along the palm y axis [m]
PALM_HALF = (0.012, 0.048, 0.046)   # palm box half sizes (x, y, z) [m], y centred at 0.045
PHALANX_WIDTH = 0.015
DISTAL_LENGTH = 0.022
PAD_CENTRE = (-0.0055, 0.002, 0.0)    # the pad box's centre in the fingertip frame [m]


def panda_urdf_path() -> Path:
    import pybullet_data
    return Path(pybullet_data.getDataPath()) / "franka_panda" / "panda.urdf"


@lru_cache(maxsize=1)
def hand_figures() -> dict:
    """The RH8D figures of ``assets/rh8d_kinematics.yaml`` (see its attribution)."""
    return yaml.safe_load(KINEMATICS_YAML.read_text())


def actuator_coupling() -> dict[str, dict[str, float]]:
    """actuator -> {finger joint: multiplier}; joint angle = multiplier x actuator command."""
    return {a: dict(v["joints"]) for a, v in hand_figures()["actuators"].items()}


def actuator_ranges() -> np.ndarray:
    """(5, 2) command range of each actuator, in :data:`ACTUATORS` order."""
    act = hand_figures()["actuators"]
    return np.array([act[a]["range"] for a in ACTUATORS], dtype=float)


def mount_transform() -> tuple[np.ndarray, np.ndarray]:
    """(xyz, R) of the palm frame in the flange frame.

    Palm -x (the grasping side) points along flange +z; palm +y (along the fingers) is the
    flange x axis turned by -45 deg about z, as the Panda's own hand is mounted.
    """
    c, s = math.cos(-math.pi / 4), math.sin(-math.pi / 4)
    x_p = np.array([0.0, 0.0, -1.0])
    y_p = np.array([c, s, 0.0])
    z_p = np.cross(x_p, y_p)
    R = np.stack([x_p, y_p, z_p], axis=1)
    xyz = np.array([0.0, 0.0, MOUNT_OFFSET]) - R @ np.array([0.0, MOUNT_AXIS_Y, 0.0])
    return xyz, R


def _rz(a: float) -> np.ndarray:
    c, s_ = math.cos(a), math.sin(a)
    return np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])


def pad_levers() -> dict[str, list[float]]:
    """finger -> distance [m] from each of its flexion joints' axes (proximal, medial, distal)
    to its pad's centre, finger straight (every flexion joint at 0). Flexion joints turn about
    their local z axis and a phalanx extends along local -y, so the levers lie in that plane."""
    fig = hand_figures()
    tip = fig["fingertip_frame"]
    R_tip = _rz(tip["rpy"][2])
    pad = np.asarray(tip["xyz"], float) + R_tip @ np.asarray(PAD_CENTRE, float)
    out = {}
    for finger in FINGERS:
        if finger == "thumb":
            L = fig["thumb_phalanx_length"]
            R_d = _rz(fig["thumb"]["distal_joint"]["rpy"][2])
        else:
            L = fig["phalanx_length"]
            R_d = np.eye(3)
        in_medial = np.array([0.0, -L, 0.0]) + R_d @ pad        # pad centre in the medial frame
        in_proximal = np.array([0.0, -L, 0.0]) + in_medial
        out[finger] = [float(np.hypot(*v[:2])) for v in (in_proximal, in_medial, pad)]
    return out


def fingertip_force_limits(max_torque: float, thumb_factor: float = 1.0,
                           servo: bool = False) -> np.ndarray:
    """(5,) a ceiling [N] on the force a finger's own motors can press its pad with, in
    :data:`FINGERS` order: every flexion joint's torque limit over its lever to the pad centre,
    summed (as if all of them pushed along the same line at once; no posture does better). A
    fingertip reading above it is not the finger's squeeze. ``max_torque``: every joint's limit,
    or with ``servo`` the stall torque of each actuator's servo, shared over its joints as
    :func:`servo_shares` says."""
    share = servo_shares() if servo else None
    out = []
    for finger, levers in pad_levers().items():
        tau = max_torque * (thumb_factor if finger == "thumb" else 1.0)
        joints = [f"{finger}_{j}" for j in ("proximal", "medial", "distal")]
        caps = [tau * (share[j] if share else 1.0) for j in joints]
        out.append(sum(c / r for c, r in zip(caps, levers)))
    return np.array(out)


def servo_shares() -> dict[str, float]:
    """finger joint -> its share of its actuator's torque: m_j / sum(m_k^2) over the actuator's
    joints k (multipliers m). Joint torques in these shares, tau_j = share_j tau, do the work of
    an actuator torque tau on the coupled motion q_j = m_j theta: sum_j m_j tau_j = tau."""
    out = {}
    for a, joints in actuator_coupling().items():
        norm = sum(m * m for m in joints.values())
        for j, m in joints.items():
            out[j] = m / norm
    return out


# --------------------------------------------------------------------------------------------
# URDF generation
def _f(v) -> str:
    return " ".join(f"{float(x):.10g}" for x in v)


def _inertial(mass: float, size) -> str:
    sx, sy, sz = size
    ixx = mass * (sy * sy + sz * sz) / 12
    iyy = mass * (sx * sx + sz * sz) / 12
    izz = mass * (sx * sx + sy * sy) / 12
    return (f'<inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="{mass:.6g}"/>'
            f'<inertia ixx="{ixx:.4g}" ixy="0" ixz="0" iyy="{iyy:.4g}" iyz="0" izz="{izz:.4g}"/>'
            f'</inertial>')


def _box_link(name: str, size, xyz, mass: float, rgba: str, collide: bool = True) -> str:
    geo = f'<geometry><box size="{_f(size)}"/></geometry>'
    org = f'<origin xyz="{_f(xyz)}" rpy="0 0 0"/>'
    inertial = _inertial(mass, size).replace('<origin xyz="0 0 0"', f'<origin xyz="{_f(xyz)}"')
    col = f"<collision>{org}{geo}</collision>" if collide else ""
    return (f'<link name="{name}">{inertial}<visual>{org}{geo}<material name="{name}_m">'
            f'<color rgba="{rgba}"/></material></visual>{col}</link>\n')


def _joint(name, kind, parent, child, xyz, rpy, axis=(0, 0, 1), limits=None, effort=0.5,
           velocity=3.0) -> str:
    s = (f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
         f'<origin xyz="{_f(xyz)}" rpy="{_f(rpy)}"/>')
    if kind != "fixed":
        lo, hi = limits
        s += (f'<axis xyz="{_f(axis)}"/><limit lower="{lo}" upper="{hi}" effort="{effort}" '
              f'velocity="{velocity}"/><dynamics damping="0.01" friction="0.0"/>')
    return s + "</joint>\n"


def hand_urdf_fragment(finger_effort: float = 0.5) -> str:
    """URDF links and joints of the hand, attached to ``panda_link8``."""
    fig = hand_figures()
    out = []
    xyz, R = mount_transform()
    out.append(_joint("hand_mount", "fixed", FLANGE_LINK, "palm", xyz, matrix_to_rpy(R)))
    # adapter plate behind the palm (on the flange side) + palm
    out.append(_box_link("palm", [2 * h for h in PALM_HALF], [0.0, 0.045, 0.0], 0.35,
                         "0.25 0.25 0.28 1"))
    L = fig["phalanx_length"]
    Lt = fig["thumb_phalanx_length"]
    tip = fig["fingertip_frame"]
    lim = fig["fingers"]["joint_limits"]
    w = PHALANX_WIDTH
    skin = "0.85 0.78 0.70 1"
    pad_rgba = "0.9 0.3 0.2 1"

    def pad(finger: str, parent: str) -> None:
        out.append(_joint(f"{finger}_pad_joint", "fixed", parent, f"{finger}_pad", tip["xyz"],
                          tip["rpy"]))
        # the pad covers the distal phalanx's palm side: 12 x 22 x 15 mm, just inside the pulp
        out.append(_box_link(f"{finger}_pad", [0.012, DISTAL_LENGTH, w], list(PAD_CENTRE),
                             0.004, pad_rgba))

    for finger in ("index", "middle", "ring", "little"):
        j = fig["fingers"][finger]
        out.append(_joint(f"{finger}_proximal", "revolute", "palm", f"{finger}_proximal_link",
                          j["xyz"], j["rpy"], limits=lim["proximal"], effort=finger_effort))
        out.append(_box_link(f"{finger}_proximal_link", [w, L, w], [0, -L / 2, 0], 0.02, skin))
        out.append(_joint(f"{finger}_medial", "revolute", f"{finger}_proximal_link",
                          f"{finger}_medial_link", [0, -L, 0], [0, 0, 0], limits=lim["medial"],
                          effort=finger_effort))
        out.append(_box_link(f"{finger}_medial_link", [w, L, w], [0, -L / 2, 0], 0.015, skin))
        out.append(_joint(f"{finger}_distal", "revolute", f"{finger}_medial_link",
                          f"{finger}_distal_link", [0, -L, 0], [0, 0, 0], limits=lim["distal"],
                          effort=finger_effort))
        out.append(_box_link(f"{finger}_distal_link", [w * 0.9, DISTAL_LENGTH, w * 0.9],
                             [0, -DISTAL_LENGTH / 2, 0], 0.01, skin, collide=False))
        pad(finger, f"{finger}_distal_link")

    t = fig["thumb"]
    ab = t["abduction_joint"]
    out.append(_joint("thumb_abduction", "revolute", "palm", "thumb_base", ab["xyz"], ab["rpy"],
                      axis=ab["axis"], limits=ab["limits"], effort=finger_effort))
    out.append(_box_link("thumb_base", [0.016, 0.014, 0.016], [0, -0.006, 0.003], 0.02, skin))
    names = [("thumb_proximal", "thumb_base", "thumb_proximal_link", t["proximal_joint"]),
             ("thumb_medial", "thumb_proximal_link", "thumb_medial_link", t["medial_joint"]),
             ("thumb_distal", "thumb_medial_link", "thumb_distal_link", t["distal_joint"])]
    for name, parent, child, j in names:
        out.append(_joint(name, "revolute", parent, child, j["xyz"], j["rpy"], limits=j["limits"],
                          effort=finger_effort))
        if name == "thumb_distal":
            out.append(_box_link(child, [w * 0.9, DISTAL_LENGTH, w * 0.9],
                                 [0, -DISTAL_LENGTH / 2, 0], 0.01, skin, collide=False))
        else:
            out.append(_box_link(child, [w, Lt, w], [0, -Lt / 2, 0], 0.02, skin))
    pad("thumb", "thumb_distal_link")
    return "".join(out)


ATTRIBUTION = ("<!-- Generated by sim/robot.py. Arm: pybullet_data franka_panda/panda.urdf "
               "(gripper removed). Hand: boxes on the kinematic figures of the Seed Robotics "
               "RH8D right hand, re-typed from seedrobotics/ros2_robothands (package "
               "seed_rh8d_description; MIT licence, (c) Nicolas Frick 2020-24 and Seed "
               "Robotics). -->\n")


def urdf_text(finger_effort: float = 0.5) -> str:
    """The whole robot's URDF, mesh paths made absolute (pybullet_data's franka meshes)."""
    src = panda_urdf_path().read_text()
    mesh_dir = panda_urdf_path().parent.as_posix()
    src = src.replace("package://meshes", f"{mesh_dir}/meshes")
    cut = src.index('<joint name="panda_hand_joint"')
    src = src[:cut]
    # drop the xacro banner and name the robot
    src = re.sub(r'<robot name="panda"[^>]*>', '<robot name="panda_rh8d">', src, count=1)
    src = src.replace('<?xml version="1.0" ?>', '<?xml version="1.0" ?>\n' + ATTRIBUTION, 1)
    return src + hand_urdf_fragment(finger_effort) + "</robot>\n"


def urdf_path(finger_effort: float = 0.5) -> Path:
    """Write (once, atomically) the generated URDF to a cache directory and return its path."""
    text = urdf_text(finger_effort)
    key = hashlib.sha1(text.encode()).hexdigest()[:12]
    d = Path(os.environ.get("TACPROMP_SIM_CACHE", Path(tempfile.gettempdir()) / "tacpromp_sim"))
    d.mkdir(parents=True, exist_ok=True)
    path = d / f"panda_rh8d_{key}.urdf"
    if not path.exists():
        fd, tmp = tempfile.mkstemp(dir=d, suffix=".urdf")
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    return path


# --------------------------------------------------------------------------------------------
@dataclass
class Robot:
    """A loaded robot in one PyBullet client, with its joint bookkeeping and controllers."""

    p: object                     # the pybullet client (a BulletClient)
    body: int
    arm: list[int]                # joint indices of panda_joint1..7
    flange: int                   # link index of panda_link8
    finger_joints: dict[str, int]  # finger joint name -> joint index
    pads: list[int]               # pad joint indices in FINGERS order (their sensors)
    arm_lower: np.ndarray
    arm_upper: np.ndarray
    arm_effort: np.ndarray
    finger_effort: float
    thumb_factor: float = 1.0
    actuator_torque: float | None = None   # [Nm] servo stall torque; None: per-joint limits
    servo_gain: float = 0.2                # position gain of the finger joints' motors
    servo_stiffness: float | None = None   # [Nm/rad] actuator stiffness below stall (None: stiff)
    servo_floor: float = 0.1
    servo_damping: float | None = None     # [Nm s/rad] torque-controlled PD servos (None: motors)

    @classmethod
    def load(cls, p, finger_effort: float, thumb_factor: float, hand=None) -> "Robot":
        """Load the robot into client ``p``. ``hand`` (a :class:`sim.config.HandConfig`, or
        None for stiff joint motors and rigid pads): the servo and pad keys, applied here."""
        body = p.loadURDF(str(urdf_path(finger_effort)), [0, 0, 0], [0, 0, 0, 1],
                          useFixedBase=True, flags=p.URDF_USE_INERTIA_FROM_FILE)
        names = {}
        lower, upper, effort = {}, {}, {}
        for j in range(p.getNumJoints(body)):
            info = p.getJointInfo(body, j)
            n = info[1].decode()
            names[n] = j
            lower[n], upper[n], effort[n] = info[8], info[9], info[10]
            if info[12].decode() == FLANGE_LINK:
                flange = j
        finger = {n: j for n, j in names.items()
                  if p.getJointInfo(body, j)[2] == p.JOINT_REVOLUTE and not n.startswith("panda")}
        pads = [names[f"{f}_pad_joint"] for f in FINGERS]
        for j in pads:
            p.enableJointForceTorqueSensor(body, j, True)
        # all motors off until commanded (PyBullet's default velocity motors would hold)
        for j in range(p.getNumJoints(body)):
            p.changeDynamics(body, j, linearDamping=0.0, angularDamping=0.0)
        arm = [names[n] for n in ARM_JOINTS]
        if hand is not None:
            for j in pads:
                kw = {"lateralFriction": hand.pad_friction}
                if getattr(hand, "pad_stiffness", None) is not None:
                    kw.update(contactStiffness=hand.pad_stiffness, contactDamping=hand.pad_damping)
                p.changeDynamics(body, j, **kw)
            if getattr(hand, "phalanx_stiffness", None) is not None:
                # the phalanges' rubber skin: soft contacts, so that a finger touching with
                # several links shares its force by their stiffness, not by the solver's choice
                for j in finger.values():
                    p.changeDynamics(body, j, contactStiffness=hand.phalanx_stiffness,
                                     contactDamping=hand.phalanx_damping)
            armature = getattr(hand, "finger_armature", None)
            if armature:
                # the gear train's reflected inertia, added about every axis of each finger link
                for j in finger.values():
                    info = p.getDynamicsInfo(body, j)
                    p.changeDynamics(body, j, localInertiaDiagonal=[float(x) + armature
                                                                    for x in info[2]])
            if getattr(hand, "servo_damping", None) is not None:
                # torque-controlled servos: the joints' own velocity motors off for good
                p.setJointMotorControlArray(body, list(finger.values()), p.VELOCITY_CONTROL,
                                            forces=[0.0] * len(finger))
        return cls(p, body, arm, flange, finger, pads,
                   np.array([lower[n] for n in ARM_JOINTS]),
                   np.array([upper[n] for n in ARM_JOINTS]),
                   np.array([effort[n] for n in ARM_JOINTS]), finger_effort, thumb_factor,
                   actuator_torque=getattr(hand, "actuator_torque", None),
                   servo_gain=float(getattr(hand, "servo_gain", 0.2)),
                   servo_stiffness=getattr(hand, "servo_stiffness", None),
                   servo_floor=float(getattr(hand, "servo_floor", None) or 0.1),
                   servo_damping=getattr(hand, "servo_damping", None))

    # ---- state ----------------------------------------------------------------------------
    def finger_targets(self, hand) -> dict[int, float]:
        """joint index -> target angle for actuator commands ``hand`` (5,), clipped to limits."""
        if not hasattr(self, "_coupled"):
            # per actuator: (joint, multiplier, lower, upper) of its joints, read once
            coupling = actuator_coupling()
            self._ranges = actuator_ranges().T
            self._coupled = []
            for a in ACTUATORS:
                joints = []
                for jn, mult in coupling[a].items():
                    j = self.finger_joints[jn]
                    info = self.p.getJointInfo(self.body, j)
                    joints.append((j, mult, info[8], info[9]))
                self._coupled.append(joints)
        hand = np.clip(np.asarray(hand, dtype=float), *self._ranges)
        out = {}
        for joints, cmd in zip(self._coupled, hand):
            for j, mult, lo, hi in joints:
                out[j] = float(np.clip(mult * cmd, lo, hi))
        return out

    def reset(self, arm_q, hand) -> None:
        """Teleport to joint angles ``arm_q`` (7,) and actuator commands ``hand`` (5,), at rest."""
        for j, q in zip(self.arm, arm_q):
            self.p.resetJointState(self.body, j, float(q), 0.0)
        for j, q in self.finger_targets(hand).items():
            self.p.resetJointState(self.body, j, q, 0.0)

    def arm_state(self) -> tuple[np.ndarray, np.ndarray]:
        s = self.p.getJointStates(self.body, self.arm)
        return np.array([x[0] for x in s]), np.array([x[1] for x in s])

    def flange_pose(self) -> np.ndarray:
        """(7,) flange position + quaternion in PyBullet's (x, y, z, w) order."""
        s = self.p.getLinkState(self.body, self.flange, computeForwardKinematics=True)
        return np.array([*s[4], *s[5]])

    def hand_measured(self) -> np.ndarray:
        """(5,) measured actuator positions (the angle of each actuator's multiplier-1 joint)."""
        js = [self.finger_joints[ACTUATOR_SENSE_JOINT[a]] for a in ACTUATORS]
        return np.array([s[0] for s in self.p.getJointStates(self.body, js)])

    # ---- control ---------------------------------------------------------------------------
    def command_arm(self, q, qd=None, gain: float = 0.8) -> None:
        """Joint position control of the arm (PyBullet's motor: PD on position and velocity)."""
        qd = np.zeros(7) if qd is None else qd
        if not hasattr(self, "_arm_forces"):
            self._arm_forces = [float(f) for f in self.arm_effort * 3]
        self.p.setJointMotorControlArray(
            self.body, self.arm, self.p.POSITION_CONTROL,
            targetPositions=np.asarray(q, dtype=float).tolist(),
            targetVelocities=np.asarray(qd, dtype=float).tolist(), forces=self._arm_forces,
            positionGains=[gain] * 7, velocityGains=[1.0] * 7)

    def command_arm_torque(self, tau) -> None:
        self.p.setJointMotorControlArray(self.body, self.arm, self.p.TORQUE_CONTROL,
                                         forces=[float(x) for x in tau])

    def release_arm_motors(self) -> None:
        """Switch off the default velocity motors so that torque control acts alone."""
        self.p.setJointMotorControlArray(self.body, self.arm, self.p.VELOCITY_CONTROL,
                                         forces=[0.0] * 7)

    def joint_torque_limits(self, js: list[int]) -> list[float]:
        """[Nm] the force limit of each finger joint's motor in ``js``: ``finger_effort``, or with
        a servo model (``actuator_torque``) its share of its actuator's stall torque
        (:func:`servo_shares`); the thumb's ``thumb_factor`` times that."""
        share = servo_shares()
        name = {j: n for n, j in self.finger_joints.items()}
        out = []
        for j in js:
            f = self.thumb_factor if name[j].startswith("thumb") else 1.0
            tau = (self.finger_effort if self.actuator_torque is None
                   else self.actuator_torque * share[name[j]])
            out.append(f * tau)
        return out

    def force_ceiling(self) -> np.ndarray:
        """(5,) :func:`fingertip_force_limits` of this robot's finger motors [N]."""
        if self.actuator_torque is None:
            return fingertip_force_limits(self.finger_effort, self.thumb_factor)
        return fingertip_force_limits(self.actuator_torque, self.thumb_factor, servo=True)

    def command_hand(self, hand, effort_scale=None) -> None:
        """Coupled joint position control: every finger joint tracks multiplier x command.

        Each joint's motor is PyBullet's position motor (a PD velocity servo solved as a
        constraint: position gain ``servo_gain``, velocity gain 1) pushing with up to its torque
        limit (:meth:`joint_torque_limits`): with a servo model the actuator's stall torque shared
        over its joints, so that a stalled finger presses with the work of one servo at its stall
        torque, sum_j m_j tau_j = stall torque. ``effort_scale`` (5,) in :data:`ACTUATORS` order:
        each actuator's joints push with up to that share of their torque limits (a servo's
        current limit; None: the full limits). With ``servo_damping`` there are no motors: the
        goal is kept and :meth:`servo_step` applies the PD torques.
        """
        t = self.finger_targets(hand)
        js = list(t)
        if not hasattr(self, "_efforts"):
            self._efforts = self.joint_torque_limits(js)
            of = {j: a for a, jn in enumerate(ACTUATORS) for n in actuator_coupling()[jn]
                  for j in [self.finger_joints[n]]}
            self._actuator_of = np.array([of[j] for j in js])
        forces = self._efforts
        if effort_scale is not None:
            scale = np.asarray(effort_scale, dtype=float)[self._actuator_of]
            forces = [float(f * s) for f, s in zip(self._efforts, scale)]
        self._hand_goal = (js, [t[j] for j in js], np.asarray(forces, dtype=float))
        if self.servo_stiffness is not None:
            self.servo_step()
            return
        self.p.setJointMotorControlArray(self.body, js, self.p.POSITION_CONTROL,
                                         targetPositions=[t[j] for j in js],
                                         forces=forces,
                                         positionGains=[self.servo_gain] * len(js),
                                         velocityGains=[1.0] * len(js))

    def servo_step(self) -> None:
        """With ``servo_stiffness``: the finger motors' force limits for the next physics step,
        from the position errors now (call before every physics step). Each actuator acts as a
        spring of stiffness K below its stall: a joint j of an actuator with multipliers m
        pushes with at most K |q*_j - q_j| / sum_k m_k^2 (the actuator torque K (theta* - theta)
        in the joint shares of :func:`servo_shares`, the joint error m_j (theta* - theta)), at
        least ``servo_floor`` of its limit and at most its limit; PyBullet's position motor does
        the pushing (it stops where it reaches the goal)."""
        js, goal, limit = self._hand_goal
        if not hasattr(self, "_servo_k"):
            norm = {}
            for a, joints in actuator_coupling().items():
                for n in joints:
                    norm[self.finger_joints[n]] = sum(m * m for m in joints.values())
            self._servo_k = np.array([self.servo_stiffness / norm[j] for j in js])
            if self.servo_damping is not None:
                self._servo_d = np.array([self.servo_damping / norm[j] for j in js])
        states = self.p.getJointStates(self.body, js)
        q = np.array([s[0] for s in states])
        if self.servo_damping is not None:
            # a PD servo as torque: tau_j = K_j (q*_j - q_j) - D_j q'_j, within the stall torque
            # (K_j = K / sum m^2: an actuator torque K (theta* - theta) on the coupled motion)
            qd = np.array([s[1] for s in states])
            tau = self._servo_k * (np.asarray(goal) - q) - self._servo_d * qd
            tau = np.clip(tau, -limit, limit)
            self.p.setJointMotorControlArray(self.body, js, self.p.TORQUE_CONTROL,
                                             forces=tau.tolist())
            return
        err = np.abs(np.asarray(goal) - q)
        forces = np.clip(self._servo_k * err, self.servo_floor * limit, limit)
        self.p.setJointMotorControlArray(self.body, js, self.p.POSITION_CONTROL,
                                         targetPositions=goal, forces=forces.tolist(),
                                         positionGains=[self.servo_gain] * len(js),
                                         velocityGains=[1.0] * len(js))
