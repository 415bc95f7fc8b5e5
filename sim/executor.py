"""Execute an arm + hand trajectory in the scene and read the tactile response on the way.

:func:`rollout` is the one stepping loop, shared by the scripted demonstrator and by
:func:`execute`: per recorded step it sets the arm's joint targets (position control, or an
inverse-dynamics torque controller) and the hand's coupled joint targets, runs ``substeps``
physics steps and records the robot state and the fingertip forces.

:func:`execute` is what an evaluation calls with an inferred motion: the scene is reset to the
world the demonstrations were recorded in, the robot starts at the trajectory's first state
(pose trajectories go through the waypoint IK of :mod:`sim.kinematics`), and the result says
whether the object ended up grasped.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from tacpromp_torch.orientation import make_continuous, xyzw_to_wxyz

from .blend import START_BLEND, blend_from, min_jerk, min_jerk_profile, start_fade  # noqa: F401
from .config import START_CONNECTS, SceneConfig
from .kinematics import forward_kinematics, inverse_kinematics
from .robot import ARM_HOME
from .scenes import World
from .tactile import TactileSensors, noise_free_reading


# a waypoint the IK misses by more than this is not reached (joint limits respected) ...
IK_TOL_POS = 0.005      # m
IK_TOL_ROT = 0.05       # rad
# ... and by more than this, unreachable: the execution stops there and fails
IK_GIVE_UP_POS = 0.03   # m
IK_GIVE_UP_ROT = 0.3    # rad
CONNECT_JOIN = 1e-3     # rad: the connected track joins the grasp branch's track this close
CONNECT_ITERS = 30      # pose-correcting IK iterations per waypoint of a connected track
# execute(guard=True): the transit (the steps before the flange comes within GUARD_REACH of its
# final position for good: the pre-grasp standoff is 10-14 cm) is checked every GUARD_EVERY
# steps for the robot closer than GUARD_MARGIN to an object (the demonstrator's own transit
# check), and lifted by the first of GUARD_LIFTS that clears it (ramps >= GUARD_RAMP steps)
GUARD_REACH = 0.15      # m
GUARD_MARGIN = 0.015    # m
GUARD_EVERY = 2
GUARD_LIFTS = (0.04, 0.08, 0.12, 0.16, 0.20)   # m
GUARD_RAMP = 10
# execute(guard_bridges=True): where a guarded path that was faded in from the start still hits,
# joint-space bridges from the start posture reaching the track at these shares of the motion
GUARD_BRIDGES = (0.2, 0.3, 0.4, 0.5)
# execute(guard_late_bridges=True): a bridge that joins the track after the transit's end is
# also kept out of every object (the hand too, the grasped object too: closer than
# LATE_BRIDGE_MARGIN) from the transit's end to its join, where the transit check no longer looks
LATE_BRIDGE_MARGIN = 0.0    # m: touching or inside (the approach itself passes within 2 cm)
# execute(posture=...): a forward track from the start is kept only if it ends this close to the
# posture asked for on every joint [rad]
POSTURE_TOL = 0.8
# execute(guard_grasp=True): over the approach and grasp (the steps from the transit's end on,
# every GUARD_EVERY) the arm's own links (not the hand) are checked for an object closer than
# GRASP_MARGIN (0: touching or inside; a demo's own forearm may pass within 1 cm of a neighbour);
# where one is, the motion ends near the demos' other grasp postures (other IK branches), else is
# turned about the vertical axis of the object the hand grasps by the first of GRASP_TURNS_DEG
# [deg] that clears (the demonstrator draws the approach's yaw about the object's axis within
# +-6..15 deg, conf/scene/*.yaml)
GRASP_MARGIN = 0.0      # m
GRASP_POSTURES = 8      # the grasp posture and at most 7 other branches' (the most demonstrated)
GRASP_TURNS_DEG = (6.0, -6.0, 12.0, -12.0)

_TOL = np.array([IK_TOL_POS, IK_TOL_ROT])
_GIVE_UP = np.array([IK_GIVE_UP_POS, IK_GIVE_UP_ROT])


@dataclass
class ExecutionResult:
    """Executed robot states and the tactile response, one row per trajectory step."""

    tactile: np.ndarray        # (T, 15) mN
    hand: np.ndarray           # (T, 5) measured actuator angles [rad]
    arm_joints: np.ndarray     # (T, 7) [rad]
    arm_pose: np.ndarray       # (T, 7) flange position + quaternion wxyz (FK of arm_joints)
    grasped: bool
    failure: str | None
    extra: dict = field(default_factory=dict)


def inverse_dynamics_torque(world: World, q_des, qd_des, qdd_des, kp=400.0, kd=40.0) -> np.ndarray:
    """Computed-torque control: tau = ID(q, qd, qdd_des + kp e + kd e_dot) (PyBullet's model)."""
    r = world.robot
    q, qd = r.arm_state()
    n = world.p.getNumJoints(r.body)
    # calculateInverseDynamics wants every movable joint of the body
    states = world.p.getJointStates(r.body, list(range(n)))
    movable = [j for j in range(n) if world.p.getJointInfo(r.body, j)[2] != world.p.JOINT_FIXED]
    pos = [states[j][0] for j in movable]
    vel = [states[j][1] for j in movable]
    acc = [0.0] * len(movable)
    a = qdd_des + kp * (q_des - q) + kd * (qd_des - qd)
    for k, j in enumerate(r.arm):
        i = movable.index(j)
        acc[i] = float(a[k])
    tau = world.p.calculateInverseDynamics(r.body, pos, vel, acc)
    return np.array([tau[movable.index(j)] for j in r.arm])


def rollout(world: World, arm_q: np.ndarray, hand: np.ndarray, sensors: TactileSensors,
            controller: str = "position", closure: "TouchClosure | None" = None
            ) -> dict[str, np.ndarray]:
    """Drive the robot along joint targets ``arm_q`` (T, 7) and actuator commands ``hand`` (T, 5).

    The robot must already be at ``arm_q[0]``. Between two recorded steps the arm targets are
    interpolated linearly over the substeps. ``closure`` (a :class:`TouchClosure`): the hand
    commands come from it, step by step, given the readings so far (else ``hand`` as it is).
    Returns (T, c) arrays: tactile [mN], hand (the commands), hand_measured, arm_joints,
    arm_pose (PyBullet's flange pose, wxyz), time and object_pose (7 per object).
    """
    p, r = world.p, world.robot
    T = len(arm_q)
    n = world.substeps
    dt = world.dt
    rec_dt = dt * n
    out = {k: [] for k in ("tactile", "hand", "hand_measured", "arm_joints", "arm_pose",
                           "object_pose")}
    if controller == "inverse_dynamics":
        r.release_arm_motors()
    elif controller != "position":
        raise ValueError(f"unknown controller {controller!r}: position or inverse_dynamics")
    prev = np.asarray(arm_q[0], dtype=float)
    prev_v = np.zeros(7)
    spring = r.servo_stiffness is not None      # finger servos of finite stiffness (sim.robot)
    for t in range(T):
        target = np.asarray(arm_q[t], dtype=float)
        v = (target - prev) / rec_dt
        if closure is None:
            cmd = hand[t]
            r.command_hand(cmd)
        else:
            cmd = closure.command(t, r)
        for k in range(1, n + 1):
            s = k / n
            q_k = prev + s * (target - prev)
            if controller == "position":
                r.command_arm(q_k, v)
            else:
                v_k = prev_v + s * (v - prev_v)
                tau = inverse_dynamics_torque(world, q_k, v_k, (v - prev_v) / rec_dt)
                r.command_arm_torque(np.clip(tau, -r.arm_effort * 3, r.arm_effort * 3))
            if spring and k > 1:
                r.servo_step()
            p.stepSimulation()
            sensors.accumulate()
        prev, prev_v = target, v
        q, _ = r.arm_state()
        fp = r.flange_pose()
        out["tactile"].append(sensors.read())
        if closure is not None:
            closure.observe(t, out["tactile"][-1])
        out["hand"].append(np.asarray(cmd, dtype=float))
        out["hand_measured"].append(r.hand_measured())
        out["arm_joints"].append(q)
        out["arm_pose"].append(np.concatenate([fp[:3], xyzw_to_wxyz(fp[3:])]))
        out["object_pose"].append(world.object_poses())
    arrays = {k: np.array(v) for k, v in out.items()}
    q = arrays["arm_pose"][:, 3:]
    arrays["arm_pose"][:, 3:] = make_continuous(q / np.linalg.norm(q, axis=1, keepdims=True))
    arrays["time"] = np.arange(T) * rec_dt
    return arrays


# the actuators' fingertips (FINGERS indices), in ACTUATORS order; thumb abduction has none
ACTUATOR_FINGERS = ([0], [], [1], [2], [3, 4])
CLOSURE_MIN_RISE = 0.05     # [rad] an actuator whose command rises less at the end does not close


class TouchClosure:
    """A touch-driven final closure: each finger closes until its fingertip force reaches the
    set point, then holds that force.

    ``hand`` (T, 5): the open-loop actuator commands; ``target_mN`` (15,): the anticipated final
    touch (e.g. a posterior's mean at the last step); a finger whose anticipated force (norm)
    is at least ``min_force`` [N] is force-driven. Each flexion actuator with a force-driven
    fingertip closes as commanded from the start of its final closure (the last step where its
    command lay within 5 % of its lowest value, counted from the lowest to the final command)
    and on past the command's end at the mean closing speed of the command's rise, up to its
    range, until the summed force (norm) of its force-driven fingertips, as the sensors read it
    at a recorded step, reaches the sum of their set points. From the next step on it holds:

    - ``hold="force"``: the position goal goes on closing as commanded (never back from where
      it was; the servo keeps pressing) and the servo's torque (current) limit becomes a force
      loop: every recorded step it is scaled by
      set point / read force (the ratio clipped to [0.5, 2], the limit to [2 %, 100 %] of the
      motors' own), so that the stalled finger presses with the set point;
    - ``hold="torque"``: the same, scaled once at the step the set point was reached;
    - ``hold="command"``: the position goal stays where it was, at full torque.

    Every other actuator (thumb abduction, fingers anticipated without contact) follows
    ``hand``. After a rollout ``held_at`` (5,) is the step at which each actuator reached its
    set point (-1: it did not; -2: not force-driven), ``set_point`` (5,) its set point [N] (nan
    where not force-driven), ``effort_scale`` (5,) its share of its torque limit after the last
    reading and ``commanded_scale`` the share its motors had in the last step.
    """

    HOLDS = ("force", "torque", "command")

    def __init__(self, hand, target_mN, min_force: float, hold: str = "force"):
        from .robot import actuator_ranges
        self.hand = np.asarray(hand, dtype=float)
        target = np.asarray(target_mN, dtype=float)
        if self.hand.ndim != 2 or self.hand.shape[1] != 5:
            raise ValueError(f"TouchClosure wants hand commands (T, 5), got {self.hand.shape}")
        if target.shape != (15,) or not np.isfinite(target).all():
            raise ValueError(f"TouchClosure wants a finite anticipated touch (15,) [mN], got "
                             f"shape {target.shape}")
        if hold not in self.HOLDS:
            raise ValueError(f"TouchClosure hold must be one of {self.HOLDS}, not {hold!r}")
        self.hold = hold
        T = len(self.hand)
        force = np.linalg.norm(target.reshape(5, 3), axis=1) / 1000.0
        self.upper = actuator_ranges()[:, 1]
        self.set_point = np.full(5, np.nan)
        self.fingers: list[list[int]] = [[] for _ in range(5)]
        self.start = np.full(5, T)
        self.end = np.full(5, T)
        self.rate = np.zeros(5)
        self.held_at = np.full(5, -2)
        self.hold_value = np.zeros(5)
        self.effort_scale = np.ones(5)
        self.commanded_scale = np.ones(5)
        for a, fingers in enumerate(ACTUATOR_FINGERS):
            wanted = [k for k in fingers if force[k] >= min_force]
            u = self.hand[:, a]
            lo = float(u.min())
            rise = float(u[-1]) - lo
            if not wanted or rise < CLOSURE_MIN_RISE:
                continue
            t0 = int(np.flatnonzero(u <= lo + 0.05 * rise)[-1])
            t1 = t0 + int(np.argmax(u[t0:] >= lo + 0.95 * rise))
            self.fingers[a] = wanted
            self.set_point[a] = float(force[wanted].sum())
            self.start[a], self.end[a] = t0, t1
            self.rate[a] = (u[t1] - u[t0]) / max(t1 - t0, 1)
            self.held_at[a] = -1
        self._last = self.hand[0].copy()

    def command(self, t: int, robot) -> np.ndarray:
        """Command ``robot``'s hand for step ``t``; returns the actuator commands (5,)."""
        cmd = self.hand[t].copy()
        for a in np.flatnonzero(self.held_at >= -1):
            if self.held_at[a] >= 0:      # the goal kept (force, torque: the closure goes on)
                cmd[a] = (self.hold_value[a] if self.hold == "command"
                          else max(cmd[a], self.hold_value[a]))
            elif t > self.end[a]:       # on past the command's end at its closing speed
                on = self.hand[self.end[a], a] + self.rate[a] * (t - self.end[a])
                cmd[a] = min(max(cmd[a], on), self.upper[a])
        self._last = cmd
        self.commanded_scale = self.effort_scale.copy()
        robot.command_hand(cmd, None if (self.effort_scale == 1.0).all() else self.effort_scale)
        return cmd

    def observe(self, t: int, reading_mN: np.ndarray) -> None:
        """The sensors' reading (15,) [mN] after step ``t``."""
        force = np.linalg.norm(np.asarray(reading_mN, dtype=float).reshape(5, 3), axis=1) / 1000.0
        for a in np.flatnonzero(self.held_at >= -1):
            f = float(force[self.fingers[a]].sum())
            if self.held_at[a] == -1:
                if t >= self.start[a] and f >= self.set_point[a]:
                    self.held_at[a] = t
                    self.hold_value[a] = self._last[a]
                    if self.hold != "command":
                        self._scale(a, f)
            elif self.hold == "force":
                self._scale(a, f)

    def _scale(self, a: int, f: float) -> None:
        ratio = np.clip(self.set_point[a] / max(f, 1e-6), 0.5, 2.0)
        self.effort_scale[a] = float(np.clip(self.effort_scale[a] * ratio, 0.02, 1.0))


def check_grasp(world: World, tactile_mN: np.ndarray, expected: list[int] | None = None,
                unexpected: list[int] | None = None) -> str | None:
    """None if the grasp held, else why not.

    ``tactile_mN`` (15,) is the final reading. Without ``expected`` fingers (execution of an
    unknown motion) a grasp needs the thumb and at least one other fingertip in contact.
    """
    s = world.scene.success
    for name in world.objects:
        dist, tilt = world.object_displacement(name)
        if tilt > np.radians(s.max_tilt_deg):
            return f"{name} knocked over"
        if dist > s.max_displacement:
            return f"{name} displaced by {dist * 100:.1f} cm"
    force = np.linalg.norm(np.asarray(tactile_mN).reshape(5, 3), axis=1) / 1000.0
    fmin = s.min_finger_force
    if expected is None:
        if force[0] < fmin or (force[1:] >= fmin).sum() < 1:
            return "not grasped"
        return None
    missing = [k for k in expected if force[k] < fmin]
    if missing:
        return f"not grasped (no contact on fingers {missing})"
    extra = [k for k in (unexpected or []) if force[k] >= 2 * fmin]
    if extra:
        return f"unexpected contact on fingers {extra}"
    return None


def execute(scene: SceneConfig | dict, arm, hand, arm_kind: str = "pose", sensor_noise="default", seed: int = 0,
            controller: str = "position", strict: bool = False, world: World | None = None,
            target: str | None = None, placement=None, start=None,
            start_blend: float = START_BLEND, touch_target=None,
            touch_hold: str = "force", guard: bool = False,
            max_joint_speed: float | None = None, start_connect: str = "fade",
            max_joint_accel: float | None = None, posture=None,
            guard_static: bool = False, guard_bridges: bool = True,
            guard_grasp: bool = False, guard_late_bridges: bool = False) -> ExecutionResult:
    """Execute arm trajectory ``arm`` (T, 7) and hand trajectory ``hand`` (T, 5) in ``scene``
    (a SceneConfig or its dict; ``world``: an already built world of it to reuse).

    ``arm_kind`` "pose": flange position + quaternion (w, x, y, z), normalised here, converted to
    joints by warm-started IK; "joints": Panda joint angles. The scene is reset to the world of
    the demonstrations and the robot teleported to the first state. Poses are tracked best
    effort: a waypoint the joint limits keep out of reach by at most ``IK_GIVE_UP_POS`` /
    ``IK_GIVE_UP_ROT`` is approached as near as the IK gets (``extra["ik_error"]`` (T, 2) holds
    every waypoint's miss [m, rad]). A stretch missed by more on the way is bridged in joint
    space between the waypoints reached on either side (``extra["bridged"]``: [a, b) runs), as
    a motion planner falls back to a joint move; if the stretch reaches the end (the grasp), the
    pose is unreachable and comes back as ``failure`` with the arm held at the last waypoint
    reached. With ``strict`` any waypoint missed by more than ``IK_TOL_POS`` / ``IK_TOL_ROT``
    raises ``ValueError``. ``controller``: "position" or
    "inverse_dynamics" (the arm; the hand follows ``hand``), or "touch": the arm by position
    control and the hand's final closure driven by touch towards ``touch_target`` (15,) [mN],
    the anticipated final touch (:class:`TouchClosure`, holding as ``touch_hold`` says;
    ``extra["closure"]`` tells each actuator's set point and the step it held at). ``target``: the object the motion should grasp; a grasp that holds
    another object instead is a failure.

    ``placement`` ({object: (x, y, yaw [rad])}, e.g. a test demo's true placement,
    :func:`sim.placement.demo_placement`) puts those objects there first (not with ``world``).
    ``start`` (arm joints (7,), hand actuator commands (5,)): the robot starts there, where it
    stands, instead of at the trajectory's first state, and moves from there into the motion:
    a pose trajectory's difference to the start pose (FK of the start joints; position, and
    rotation about one axis) fades out by minimum jerk over the first ``start_blend`` share of
    the trajectory, as a Cartesian transit, and is tracked forward from the start posture (on
    its IK branch) where that reaches every waypoint; a joint-space difference left at the
    start (another branch) and the hand's difference fade out over the same share
    (``start_connect="fade"``, the default), which moves the flange off the poses while it
    fades; ``start_connect="nullspace"``: the poses tracked from the start posture, which
    migrates onto the path's own track in the arm's null space over the same share
    (:func:`connect_track`; ``extra["start_connect"]``: the step it joined at, "fade" where it
    did not and the fade was used, "own" where the track began at the start anyway).

    ``guard`` (pose trajectories): before the rollout, the joint path is checked kinematically
    against the objects (every object, closer than ``GUARD_MARGIN``, as the demonstrator checks
    its transits) over the transit, the steps before the flange comes within ``GUARD_REACH`` of
    its final position for good. A path that hits one is lifted there (a smooth vertical
    offset of the poses over the transit, ``GUARD_LIFTS`` tried in turn, the approach and grasp
    untouched) and tracked again; the first lift that clears every object is executed, else the
    motion as inferred. ``extra["guard"]`` tells the transit's end, the steps that hit, the lift
    used [m] and whether the path was cleared. The guard knows the objects where the world
    holds them (the measured placement of a real cell), never which one is the target. With
    ``guard_static`` it also checks that the robot does not penetrate a static body (the table,
    the objects' stands), as the demonstrator's transit check does. With ``guard_bridges`` (the
    default; False: the guard as before session #16), a path that hits and was faded in from
    ``start`` (the start on another IK branch than the track) first tries other connections
    from the start: joint-space bridges by minimum jerk from the start posture onto the track
    (:func:`bridge_in`, reaching it at each share of ``GUARD_BRIDGES``), then the lifts, each
    lifted path with the same bridges where its fade hits; of the bridges that clear, the one
    whose flange stays nearest the poses is kept (``extra["guard"]["connect"]``: its share,
    present only where a bridge was used). The fade's joint interpolation ignores the poses,
    and the lifts cannot move it (docs/results.md, *Bridges from the start*). With
    ``guard_late_bridges`` a bridge that joins the track after the transit's end (a share of
    0.4-0.5 of a 200-step motion) must also keep the whole robot out of every object (closer
    than ``LATE_BRIDGE_MARGIN``) from the transit's end to its join: the bridge leaves the
    inferred poses there, where the transit check no longer looks (docs/results.md, *Late
    bridges*).

    ``max_joint_speed`` [rad/s] (None: as inferred): the arm is never commanded faster than
    this on any joint. The joint path and the hand commands are followed in order along the
    same path (:func:`retime`), slowed where a step would be faster, so the execution may take
    more steps than the motion; the result's arrays are then read at the executed step that
    reached each step of the motion (its last row is the execution's last step), and
    ``extra["retimed"]`` tells the executed steps and each motion step's executed step
    (``extra``'s own arrays and ``touch_artefacts`` stay in executed steps; ``object_moved``
    is given in the motion's steps). ``max_joint_accel`` [rad/s^2] (with ``max_joint_speed``;
    None: no limit): no joint is commanded to accelerate faster either (:func:`retime_accel`:
    the joint path made C2 by a cubic spline through its waypoints and timed along it; the
    motion then starts and ends at rest), so that a path that turns sharply in joint space is
    slowed there rather than commanded as a jump of speed the arm's servos cannot follow
    (docs/sim.md, *Execution*).

    ``posture`` (7,) arm joints (pose trajectories; None: the rest posture): the IK branch the
    motion should end on, e.g. the demonstrations' grasp posture. The grasp is solved from it
    and the solution nearest to it kept, the path tracked backwards from there; a forward track
    from ``start`` is kept only if it ends within ``POSTURE_TOL`` rad of it on every joint.
    """
    if max_joint_accel is not None and max_joint_speed is None:
        raise ValueError("execute: max_joint_accel needs max_joint_speed (the speed limit the "
                         "acceleration-limited timing keeps too)")
    alternatives = np.zeros((0, 7))
    if posture is not None:
        posture = np.asarray(posture.detach().cpu() if hasattr(posture, "detach") else posture,
                             dtype=float)
        if posture.ndim not in (1, 2) or posture.shape[-1] != 7 or not len(posture) or \
                not np.isfinite(posture).all():
            raise ValueError(f"execute: posture wants 7 finite arm joints (or (k, 7): the "
                             f"posture, then the alternatives of guard_grasp), got shape "
                             f"{posture.shape}")
        if posture.ndim == 2:
            posture, alternatives = posture[0], posture[1:]
    if start_connect not in START_CONNECTS:
        raise ValueError(f"execute: start_connect must be one of {START_CONNECTS}, got "
                         f"{start_connect!r}")
    arm = np.asarray(arm.detach().cpu() if hasattr(arm, "detach") else arm, dtype=float)
    hand = np.asarray(hand.detach().cpu() if hasattr(hand, "detach") else hand, dtype=float)
    if arm.ndim != 2 or arm.shape[1] != 7 or hand.shape != (len(arm), 5):
        raise ValueError(f"execute wants arm (T, 7) and hand (T, 5), got {arm.shape}, {hand.shape}")
    if controller == "touch":
        if touch_target is None:
            raise ValueError("execute: controller 'touch' needs touch_target, the anticipated "
                             "final touch (15,) [mN]")
        touch_target = np.asarray(touch_target.detach().cpu() if hasattr(touch_target, "detach")
                                  else touch_target, dtype=float)
        TouchClosure(hand, touch_target, 0.0, touch_hold)     # its input checks, up front
    elif touch_target is not None:
        raise ValueError(f"execute: touch_target is for controller 'touch', not {controller!r}")
    elif controller not in ("position", "inverse_dynamics"):
        raise ValueError(f"unknown controller {controller!r}: position, inverse_dynamics or touch")
    if start is not None:
        start = (np.asarray(start[0], dtype=float).reshape(-1),
                 np.asarray(start[1], dtype=float).reshape(-1))
        if start[0].shape != (7,) or start[1].shape != (5,):
            raise ValueError(f"start wants arm joints (7,) and hand (5,), got "
                             f"{start[0].shape}, {start[1].shape}")
    own = world is None
    if placement is not None:
        if not own:
            raise ValueError("execute: placement needs a world built here (world=None)")
        from .placement import placed_scene
        scene = placed_scene(SceneConfig.coerce(scene), placement)
    if own:
        world = World.build(scene)
    try:
        if target is not None and target not in world.objects:
            raise ValueError(f"unknown target object {target!r}: the scene has "
                             f"{list(world.objects)}")
        failure, extra = None, {}
        if arm_kind == "pose":
            poses = arm.copy()
            poses[:, 3:] /= np.linalg.norm(poses[:, 3:], axis=1, keepdims=True)
            if start is not None:
                poses = blend_from(poses, forward_kinematics(torch.as_tensor(start[0]))
                                   .numpy(), start_blend)
            q_arm, ik_err, runs, failure, message = _joint_path(poses, seed, start, start_blend,
                                                                world, start_connect, extra,
                                                                posture)
            extra["ik_error"] = ik_err
            track = extra.pop("_track", None)     # the track a fade was applied to, if one was
            missed = (ik_err > _TOL).any(axis=1)
            if strict and missed.any():
                t = int(np.flatnonzero(missed)[0])
                raise ValueError(f"unreachable pose at step {t}: position {poses[t, :3].tolist()}, "
                                 f"{_miss_text(ik_err[t])}")
            if message is not None:
                extra["message"] = message
            if q_arm is None:           # unreachable from the first waypoint on
                return ExecutionResult(np.zeros((0, 15)), np.zeros((0, 5)), np.zeros((0, 7)),
                                       np.zeros((0, 7)), False, failure, extra)
            extra["bridged"] = runs
        elif arm_kind == "joints":
            q_arm = arm
            if start is not None:
                q_arm = _fade_in(q_arm, start[0], start_blend, world.robot)
        else:
            raise ValueError(f"arm_kind must be 'pose' or 'joints', not {arm_kind!r}")
        if start is not None:       # from where the robot stands into the motion
            hand = hand + start_fade(len(hand), start_blend)[:, None] * (start[1] - hand[0])
            q_arm[0], hand[0] = start
        if guard and arm_kind == "pose" and failure is None:
            # steer clear of the objects on the way (before the rollout, kinematically)
            guarded = _guard_transit(world, poses, q_arm, hand, seed, start, start_blend,
                                     start_connect, posture, guard_static,
                                     track if guard_bridges else None, guard_late_bridges)
            extra["guard"] = guarded.pop("info")
            if guarded:
                q_arm = guarded["q_arm"]
                if "ik_error" in guarded:        # a lifted path (a bridge keeps the track's)
                    extra["ik_error"], extra["bridged"] = guarded["ik_error"], guarded["bridged"]
            if guard_grasp:
                # and the arm's own links clear of the objects over the approach and grasp
                turned = _guard_grasp(world, poses, q_arm, hand, seed, start, start_blend,
                                      start_connect, posture, guard_static, guard_bridges,
                                      alternatives, guard_late_bridges)
                arm_info = turned.pop("info")
                if turned:           # the transit keys then tell the turned (executed) path's
                    q_arm = turned["q_arm"]
                    extra["ik_error"], extra["bridged"] = turned["ik_error"], turned["bridged"]
                    extra["guard"] = {**turned["transit"], "unturned": extra["guard"]}
                extra["guard"].update(arm_info)
        path_of = None               # with max_joint_speed: each executed step's place on the path
        if max_joint_accel is not None:      # speed and acceleration limited, on a C2 path
            q_arm, hand, path_of = retime_accel(q_arm, hand, max_joint_speed, max_joint_accel,
                                                world.dt * world.substeps)
        elif max_joint_speed is not None:    # (a touch closure then runs on the slowed hand)
            q_arm, hand, path_of = retime(q_arm, hand, max_joint_speed,
                                          world.dt * world.substeps)
        world.reset(q_arm[0], hand[0])
        sensors = TactileSensors(world.robot, sensor_noise, np.random.default_rng(seed))
        closure = None
        if controller == "touch":
            closure = TouchClosure(hand, touch_target, world.scene.success.min_finger_force,
                                   touch_hold)
        rec = rollout(world, q_arm, hand, sensors,
                      "position" if controller == "touch" else controller, closure)
        if closure is not None:
            extra["closure"] = {"set_point": closure.set_point.tolist(),
                                "held_at": closure.held_at.tolist(),
                                "start": closure.start.tolist(),
                                "effort_scale": closure.effort_scale.tolist(),
                                "last_step_effort_scale": closure.commanded_scale.tolist()}
        if failure is None:
            failure = check_grasp(world, rec["tactile"][-1] if world.scene.check_noisy
                                  else noise_free_reading(world.robot))
        if failure is None and target is not None:
            failure = _check_target(world, target)
        extra["object_moved"] = _first_moved(world, rec["object_pose"])
        if path_of is not None:
            # back onto the motion's steps: the executed step that reached each of them
            at = np.searchsorted(path_of, np.arange(len(arm)) - 1e-9)
            extra["retimed"] = {"executed_steps": len(path_of), "step_of": at.tolist(),
                                "max_joint_speed": float(max_joint_speed),
                                "max_joint_accel": (None if max_joint_accel is None
                                                    else float(max_joint_accel)),
                                "arm_joints": rec["arm_joints"], "tactile": rec["tactile"]}
            extra["object_moved"] = {k: int(np.floor(path_of[t] + 1e-9))
                                     for k, t in extra["object_moved"].items()}
            for key in ("tactile", "hand_measured", "arm_joints"):
                rec[key] = rec[key][at]
        # readings that are not touch (a pad reading force with nothing in contact, or above
        # what the finger motors can press with): a failed demo when recording; in an execution
        # reported beside the result, which they do not change
        extra["touch_artefacts"] = [list(e) for e in sensors.events]
        pose = forward_kinematics(torch.as_tensor(rec["arm_joints"])).numpy()
        if arm_kind == "pose" and np.dot(pose[0, 3:], arm[0, 3:]) < 0:
            pose[:, 3:] *= -1
        return ExecutionResult(rec["tactile"], rec["hand_measured"], rec["arm_joints"], pose,
                               failure is None, failure,
                               {**extra, "hand_command": rec["hand"], "arm_command": q_arm,
                                "object_pose": rec["object_pose"],
                                "pybullet_pose": rec["arm_pose"], "time": rec["time"]})
    finally:
        if own:
            world.close()


def retime(q: np.ndarray, hand: np.ndarray, max_speed: float, dt: float
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The joint path ``q`` (T, 7) and hand commands ``hand`` (T, 5) followed in order, one
    executed step of ``dt`` [s] at a time, never faster than ``max_speed`` [rad/s] on any
    joint and never ahead of the motion's own timing (at most one of its steps per step).

    The path is the polyline through ``q``; each executed step advances along it as far as the
    limit allows (bisection), the hand at the same place on its own polyline. Returns
    (q (T', 7), hand (T', 5), place (T',): each executed step's place on the path, 0 .. T-1),
    T' >= T; a motion within the limit comes back unchanged (T' = T)."""
    if not (np.isfinite(max_speed) and max_speed > 0):
        raise ValueError(f"max_joint_speed must be a positive number [rad/s], got {max_speed!r}")
    q = np.asarray(q, dtype=float)
    hand = np.asarray(hand, dtype=float)
    T, lim = len(q), max_speed * dt
    if T < 2 or (np.abs(np.diff(q, axis=0)) <= lim).all():
        return q, hand, np.arange(T, dtype=float)

    def at(x: np.ndarray, s: float) -> np.ndarray:
        i = min(int(np.floor(s)), T - 2)
        return x[i] + (s - i) * (x[i + 1] - x[i])

    places, cur = [0.0], 0.0
    while cur < T - 1:
        here, nxt = at(q, cur), min(cur + 1.0, T - 1.0)
        if np.abs(at(q, nxt) - here).max() > lim:
            lo, hi = cur, nxt                 # lo within the limit, hi beyond it
            for _ in range(40):
                mid = 0.5 * (lo + hi)
                if np.abs(at(q, mid) - here).max() > lim:
                    hi = mid
                else:
                    lo = mid
            nxt = lo
            if nxt - cur < 1e-9:              # cannot happen for a finite path; never loop forever
                raise RuntimeError("retime: no progress along the path")
        places.append(nxt)
        cur = nxt
    places = np.array(places)
    q2 = np.stack([at(q, s) for s in places])
    h2 = np.stack([at(hand, s) for s in places])
    q2[-1], h2[-1] = q[-1], hand[-1]
    return q2, h2, places


def retime_accel(q: np.ndarray, hand: np.ndarray, max_speed: float, max_accel: float,
                 dt: float, grid: int = 8) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`retime` with a joint acceleration limit too: the joint path ``q`` (T, 7) and the
    hand commands ``hand`` (T, 5) followed along the same path, never faster than
    ``max_speed`` [rad/s], never accelerating a joint by more than ``max_accel`` [rad/s^2] and
    never ahead of the motion's own timing (at most one of its steps per executed step of
    ``dt`` [s]). The motion starts and ends at rest.

    The arm's path is the cubic spline through the waypoints (C2: a polyline's corners would
    need an infinite acceleration however slowly they were passed); the hand follows the same
    place on its own polyline. The timing is a time-optimal path parameterisation by the
    forward-backward passes of time-optimal path following (e.g. Pham & Pham, "A new approach
    to time-optimal path parametrization based on reachability analysis", IEEE T-RO 2018) on a
    grid of ``grid`` points per waypoint: with s the place on the path [waypoints] and u =
    (ds/dt)^2, a joint moves at q'(s) sqrt(u) and accelerates at q'(s) s'' + q''(s) u; the
    speeds bound u at each grid point, and the accelerations bound s'' = (u_next - u) / (2 ds)
    between two: the backward pass gives the largest u from which the rest of the path can
    still be followed, the forward pass accelerates as much as allowed under it. Where the path
    turns sharply in joint space (a joint reverses) the arm slows down there instead of being
    commanded an acceleration no servo follows. The executed steps sample s(t) every ``dt``.
    Returns (q (T', 7), hand (T', 5), place (T',)) as :func:`retime`."""
    from scipy.interpolate import CubicSpline
    if not (np.isfinite(max_speed) and max_speed > 0):
        raise ValueError(f"max_joint_speed must be a positive number [rad/s], got {max_speed!r}")
    if not (np.isfinite(max_accel) and max_accel > 0):
        raise ValueError(f"max_joint_accel must be a positive number [rad/s^2], got "
                         f"{max_accel!r}")
    q = np.asarray(q, dtype=float)
    hand = np.asarray(hand, dtype=float)
    T = len(q)
    if T < 3:
        return retime(q, hand, max_speed, dt)
    spline = CubicSpline(np.arange(T, dtype=float), q, axis=0)
    h = 1.0 / grid
    s_grid = np.arange(0, (T - 1) * grid + 1) * h
    d1, d2 = spline(s_grid, 1), spline(s_grid, 2)                # q'(s), q''(s): (n, 7)
    n, a, eps = len(s_grid), max_accel, 1e-12
    moving = np.abs(d1) > eps
    inv = np.where(moving, 1.0 / np.where(moving, np.abs(d1), 1.0), 0.0)      # 1 / |q'|
    beta = np.where(moving, -d2 / np.where(moving, d1, 1.0), 0.0)
    # s'' lies in [max_j (-a/|q'_j| + beta_j u), min_j (a/|q'_j| + beta_j u)] (the moving j);
    # the largest u at each point: the speeds, the motion's own timing, the joints that do not
    # move there (their acceleration is q'' u alone) and that interval not being empty
    u_max = np.full(n, 1.0 / dt ** 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        u_max = np.minimum(u_max, np.where(moving, (max_speed * inv) ** 2, np.inf).min(1))
        u_max = np.minimum(u_max, np.where(~moving & (np.abs(d2) > eps),
                                           a / np.abs(d2), np.inf).min(1))
        diff = beta[:, :, None] - beta[:, None, :]
        room = a * (inv[:, :, None] + inv[:, None, :])
        pair = moving[:, :, None] & moving[:, None, :] & (diff > eps)
        u_max = np.minimum(u_max, np.where(pair, room / np.where(pair, diff, 1.0),
                                           np.inf).min((1, 2)))

    # per grid point, the moving joints' terms (the passes below are sequential: small arrays)
    g = 1 + 2 * h * beta                     # u_next = u (1 + 2 h beta) + 2 h (s'' terms)
    w = 2 * h * a * inv
    any_moving = moving.any(1)
    with np.errstate(divide="ignore", invalid="ignore"):
        # reaching u_next >= 0 at the highest s'' bounds u where g < 0, whatever comes next
        cap = np.minimum(u_max, np.where(moving & (g < -eps), w / np.where(g < -eps, -g, 1.0),
                                         np.inf).min(1))
    down = moving & (g > eps)
    dec = [list(zip(w[i][down[i]].tolist(), g[i][down[i]].tolist())) for i in range(n)]
    lin = [list(zip((a * inv[i][moving[i]]).tolist(), beta[i][moving[i]].tolist()))
           for i in range(n)]
    cap, any_moving = cap.tolist(), any_moving.tolist()
    # backward: the largest u_i from which u_{i+1} <= K_{i+1} is reachable (u + 2 h s'' <= K with
    # s'' at its lowest) and u_{i+1} >= 0 stays reachable (u + 2 h s'' >= 0 at its highest)
    K = [0.0] * n
    for i in range(n - 2, -1, -1):
        if any_moving[i]:
            k = K[i + 1]
            u = min([cap[i]] + [(k + wj) / gj for wj, gj in dec[i]])
        else:
            u = min(cap[i], K[i + 1])
        K[i] = max(u, 0.0)
    # forward: from rest, accelerate as much as allowed while staying under K
    U = [0.0] * n
    for i in range(n - 1):
        u = U[i]
        if any_moving[i]:
            hi = min([aj + bj * u for aj, bj in lin[i]])
            lo = max([bj * u - aj for aj, bj in lin[i]])
            nxt = max(u + 2 * h * hi, u + 2 * h * lo)
        else:
            nxt = K[i + 1]
        U[i + 1] = min(max(nxt, 0.0), K[i + 1])
    U = np.array(U)
    speed = np.sqrt(U)
    with np.errstate(divide="ignore"):
        seg = 2 * h / (speed[:-1] + speed[1:])           # time from one grid point to the next
    seg = np.maximum(np.where(np.isfinite(seg), seg, h * dt), h * dt)
    times = np.concatenate([[0.0], np.cumsum(seg)])
    steps = int(np.ceil(times[-1] / dt - 1e-9)) + 1
    # s(t) within each piece at its constant s'' = (u_{i+1} - u_i) / (2 h): a place linear in
    # time would change the speed in jumps at the grid points, accelerations the limit forbids
    t = np.arange(steps) * dt
    k = np.clip(np.searchsorted(times, t, side="right") - 1, 0, n - 2)
    tau = np.minimum(t - times[k], seg[k])
    acc = (U[k + 1] - U[k]) / (2 * h)
    places = np.minimum(s_grid[k] + speed[k] * tau + 0.5 * acc * tau ** 2, s_grid[k + 1])
    places = np.maximum.accumulate(np.clip(places, 0.0, T - 1.0))
    places[-1] = T - 1.0
    q2 = spline(places)
    idx = np.minimum(np.floor(places).astype(int), T - 2)
    h2 = hand[idx] + (places - idx)[:, None] * (hand[idx + 1] - hand[idx])
    q2[0], q2[-1], h2[-1] = q[0], q[-1], hand[-1]
    return q2, h2, places


def _fade_in(q: np.ndarray, start: np.ndarray, share: float, robot) -> np.ndarray:
    """Joint path ``q`` (T, 7) moved to begin at ``start`` (7,): the difference fades out by
    minimum jerk over ``share`` of the steps, within the joint limits."""
    return np.clip(q + start_fade(len(q), share)[:, None] * (start - q[0]), robot.arm_lower,
                   robot.arm_upper)


def _joint_path(poses: np.ndarray, seed: int, start, start_blend: float, world: World,
                start_connect: str = "fade", info: dict | None = None, posture=None):
    """The joints that track ``poses`` (T, 7) in ``execute``: (q_arm (T, 7) or None when the
    first waypoint is already out of reach, ik_err (T, 2), bridged runs, failure, message).

    A stretch out of reach on the way is bridged in joint space between the waypoints reached
    on either side; a stretch that reaches the end (the grasp) is a failure, the arm held at
    the last waypoint reached; with ``start`` the path fades in from the start joints
    (``start_connect="fade"``), or, with ``"nullspace"``, is tracked from the start posture
    and pulled onto the path's own track in the arm's null space (:func:`connect_track`),
    the fade kept where that does not join (``info["start_connect"]``: the step it joined at,
    "fade", or "own" where the track begins at the start posture and needs no connection)."""
    q_arm, ik_err = _track(poses, seed, start=None if start is None else start[0],
                           posture=posture)
    failure = message = None
    runs = _runs(np.flatnonzero((ik_err > _GIVE_UP).any(axis=1)))
    if runs and runs[-1][1] == len(poses):
        # the grasp end is out of reach: held at the last waypoint reached before it
        step = runs[-1][0]
        failure = f"unreachable pose at step {step}"
        message = f"{failure}: {_miss_text(ik_err[step])}"
        if step == 0:
            return None, ik_err, runs, failure, message
        q_arm[step:] = q_arm[step - 1]
        runs = runs[:-1]
    # a stretch of the path out of reach on the way: bridged in joint space between the
    # waypoints reached on either side (from the first one reached, if it is the start)
    for a, b in runs:
        if a == 0:
            q_arm[:b] = q_arm[b]
        else:
            s_ = np.linspace(0.0, 1.0, b - a + 2)[1:-1, None]
            q_arm[a:b] = (1 - s_) * q_arm[a - 1] + s_ * q_arm[b]
    if start is not None:
        joined = None
        # a track that begins where the robot stands (the forward track from the start
        # reached every waypoint) needs no connection
        own = bool(np.abs(q_arm[0] - start[0]).max() < CONNECT_JOIN)
        if start_connect == "nullspace" and failure is None and not own:
            joined = connect_track(poses, start[0], q_arm, start_blend)
        if info is not None and start_connect != "fade":
            info["start_connect"] = "own" if own else "fade" if joined is None else joined[1]
        if joined is None and not own and info is not None:
            info["_track"] = q_arm.copy()       # the track before the fade (the guard's bridges)
        q_arm = joined[0] if joined is not None else _fade_in(q_arm, start[0], start_blend,
                                                               world.robot)
    return q_arm, ik_err, runs, failure, message


@torch.inference_mode()
def connect_track(poses: np.ndarray, start: np.ndarray, q_ref: np.ndarray, share: float,
                  damping: float = 0.02) -> tuple[np.ndarray, int] | None:
    """Joints (T, 7) that track ``poses`` (T, 7) from the posture ``start`` (7,) and join the
    track ``q_ref`` (T, 7) of the same poses, or None where that fails.

    The arm is redundant: a pose is reached by a one-parameter family of postures, and the
    start posture may lie on another part of it than ``q_ref`` (the grasp branch). Fading the
    joint difference out (``_fade_in``) moves the flange off the poses while it fades (by up to
    30 cm, measured on hardness test motions). Here every waypoint is tracked (damped
    least-squares steps, warm-started from the last waypoint, to the IK's tolerance where the
    joint limits allow), and each waypoint first takes
    one step towards ``q_ref[t]`` projected on the null space of the Jacobian, a share
    ``g(t)`` of the way (minimum jerk from 0 at step 0 to 1 after ``share`` of the steps): the
    posture migrates along the self-motion of the poses. From the first step after the blend
    where it is within ``CONNECT_JOIN`` of ``q_ref`` on every joint, ``q_ref`` is used as it is
    (the grasp is tracked exactly as without a start). None (the caller fades instead) if a
    waypoint is missed by more than the executor gives up at (``IK_GIVE_UP_POS`` /
    ``IK_GIVE_UP_ROT``: the start posture cannot follow the poses there) or the track never
    joins (joint limits between the branches); else (joints, the step joined at)."""
    from .kinematics import PandaChain, dls
    from tacpromp_torch.orientation import quaternion_to_matrix
    T = len(poses)
    kin = PandaChain(torch.float64)
    lim = kin.limits.to(torch.float64)
    lo, hi = lim[:, 0], lim[:, 1]
    tp = torch.as_tensor(poses[:, :3], dtype=torch.float64)
    tR = quaternion_to_matrix(torch.as_tensor(poses[:, 3:], dtype=torch.float64))
    ref = torch.as_tensor(q_ref, dtype=torch.float64)
    n_blend = max(1, round(share * (T - 1)))
    gain = min_jerk_profile(T, n_blend)
    eye = torch.eye(6, dtype=torch.float64)
    q = torch.minimum(torch.maximum(torch.as_tensor(start, dtype=torch.float64)[None], lo), hi)
    out = np.empty((T, 7))
    for t in range(T):
        if gain[t] > 0:
            J = kin.jacobian(q)                                            # (1, 6, 7)
            JJt = J @ J.transpose(-1, -2) + damping ** 2 * eye
            d = gain[t] * (ref[t:t + 1] - q)                               # (1, 7)
            d = d - (J.transpose(-1, -2) @ torch.linalg.solve(JJt, (J @ d[..., None])))[..., 0]
            q = torch.minimum(torch.maximum(q + d, lo), hi)
        q, err = dls(kin, q, tp[t:t + 1], tR[t:t + 1], lim, CONNECT_ITERS, damping,
                     IK_TOL_POS * 0.05, IK_TOL_ROT * 0.05)
        if float(err[0, :3].norm()) > IK_GIVE_UP_POS or float(err[0, 3:].norm()) > IK_GIVE_UP_ROT:
            return None
        out[t] = q[0].numpy()
        if t >= n_blend and float((q[0] - ref[t]).abs().max()) < CONNECT_JOIN:
            out[t:] = q_ref[t:]
            return out, t
    return None


def transit_end(positions: np.ndarray, reach: float = None) -> int:
    """The step after which the flange positions (T, 3) stay within ``reach`` [m] of the last
    one (the approach and grasp follow): the length of the transit."""
    reach = GUARD_REACH if reach is None else reach
    far = np.flatnonzero(np.linalg.norm(positions - positions[-1], axis=1) > reach)
    return int(far[-1]) + 1 if len(far) else 0


def path_hits(world: World, q_arm: np.ndarray, hand: np.ndarray, steps: range,
              margin: float = None, static: bool = False) -> list[int]:
    """The steps of ``steps`` at which the robot, put at ``q_arm[t]`` / ``hand[t]``, comes
    closer than ``margin`` to any object or, with ``static``, penetrates a static body (the
    table, the objects' stands: the demonstrator's own transit check, ``sim.demonstrator``)
    (PyBullet's closest points; nothing is simulated; the robot is left wherever the last
    check put it)."""
    margin = GUARD_MARGIN if margin is None else margin
    r, bodies = world.robot, [o.body for o in world.objects.values()]
    stands = list(world.extra.get("static", [])) if static else []
    out = []
    for t in steps:
        r.reset(q_arm[t], hand[t])
        if any(world.p.getClosestPoints(r.body, b, margin) for b in bodies) or \
                any(world.p.getClosestPoints(r.body, b, 0.0) for b in stands):
            out.append(int(t))
    return out


def lift_profile(T: int, first: int, last: int, end: int, ramp: int = None) -> np.ndarray:
    """(T,) 0 at step 0, rising by minimum jerk to 1 by step ``first`` (or ``ramp`` steps,
    whichever is later), 1 to step ``last``, falling by minimum jerk to 0 at step ``end`` (at
    least ``ramp`` steps after ``last``), 0 after."""
    ramp = GUARD_RAMP if ramp is None else ramp
    t = np.arange(T, dtype=float)
    up = min_jerk(np.clip(t / max(first, ramp, 1), 0.0, 1.0))
    down = min_jerk(np.clip((end - t) / max(end - last, ramp, 1), 0.0, 1.0))
    return np.minimum(up, down)


def bridge_in(track: np.ndarray, start: np.ndarray, share: float) -> np.ndarray:
    """Joints (T, 7): from the posture ``start`` (7,) by minimum jerk in joint space onto the
    joint path ``track`` (T, 7), reaching it after ``share`` of the steps, ``track`` after (a
    joint move onto the track, where the fade of ``_fade_in`` blends the two over the way)."""
    out = track.copy()
    n = bridge_join(len(track), share)
    s = min_jerk(np.arange(n + 1) / n)[:, None]
    out[:n] = start + s[:n] * (track[n] - start)          # step n on: the track, exactly
    return out


def bridge_join(T: int, share: float) -> int:
    """The step at which :func:`bridge_in` of a ``T``-step track with ``share`` is on the track."""
    return max(1, round(share * (T - 1)))


def late_bridge_clear(world: World, q: np.ndarray, hand: np.ndarray, share: float,
                      end: int) -> bool:
    """Whether the bridge ``q`` (T, 7) of ``share`` (:func:`bridge_in`) keeps the robot (every
    link) out of every object (closer than ``LATE_BRIDGE_MARGIN``) from the transit's end
    ``end`` to its join, every ``GUARD_EVERY`` step (True where it joins by ``end``)."""
    steps = range(end, bridge_join(len(q), share), GUARD_EVERY)
    return not path_hits(world, q, hand, steps, margin=LATE_BRIDGE_MARGIN)


def _off_poses(q: np.ndarray, poses: np.ndarray) -> float:
    """The largest distance [m] between the flange of joints ``q`` (T, 7) and ``poses``' positions."""
    fk = forward_kinematics(torch.as_tensor(q)).numpy()[:, :3]
    return float(np.linalg.norm(fk - poses[:, :3], axis=1).max())


def _guard_transit(world: World, poses, q_arm, hand, seed, start, start_blend,
                   start_connect: str = "fade", posture=None, static: bool = False,
                   track: np.ndarray | None = None, late: bool = False) -> dict:
    """``execute(guard=True)``: {"info": ...} and, where a lift or a bridge cleared the path,
    its q_arm, ik_error and bridged runs. ``track``: the joint path the start was faded into
    (given with ``guard_bridges``), whose bridges are tried where the faded path hits; None: no
    bridges, for the lifted paths either (also where the unlifted path needed no fade).
    ``late`` (``guard_late_bridges``): a bridge joining after the transit's end must also be in
    no object from there to its join (:func:`late_bridge_clear`)."""
    end = transit_end(poses[:, :3])
    steps = range(1, end, GUARD_EVERY)
    world.p.restoreState(world.state_id)        # the objects where the world placed them
    hits = path_hits(world, q_arm, hand, steps, static=static)
    info = {"transit_end": end, "hits": hits[:3], "n_hits": len(hits), "lift_m": 0.0,
            "cleared": not hits}
    out = {"info": info}
    if not hits:
        return out

    def bridged(track_, poses_):
        """The clear bridge of ``track_`` whose flange stays nearest ``poses_``, or None."""
        if track_ is None or start is None:
            return None
        clear = [(share, bridge_in(track_, start[0], share)) for share in GUARD_BRIDGES]
        clear = [(share, q) for share, q in clear
                 if not path_hits(world, q, hand, steps, static=static)]
        if late:        # and in no object from the transit's end to where it joins
            kept = [(share, q) for share, q in clear if late_bridge_clear(world, q, hand, share,
                                                                          end)]
            if len(kept) < len(clear):
                info["late_rejected"] = info.get("late_rejected", 0) + len(clear) - len(kept)
            clear = kept
        return min(clear, key=lambda c: _off_poses(c[1], poses_)) if clear else None

    got = bridged(track, poses)
    if got is not None:
        info.update(cleared=True, connect=got[0])
        out.update(q_arm=got[1])
        return out
    for h in GUARD_LIFTS:
        lifted = poses.copy()
        lifted[:, 2] += h * lift_profile(len(poses), hits[0], hits[-1], end)
        seen = {}
        q2, err2, runs2, failure, _ = _joint_path(lifted, seed, start, start_blend, world,
                                                    start_connect, seen, posture)
        if q2 is None or failure is not None:
            continue
        if start is not None:
            q2[0] = start[0]
        if not path_hits(world, q2, hand, steps, static=static):
            info.update(lift_m=h, cleared=True)
            out.update(q_arm=q2, ik_error=err2, bridged=runs2)
            break
        got = bridged(seen.get("_track") if track is not None else None, lifted)
        if got is not None:
            info.update(lift_m=h, cleared=True, connect=got[0])
            out.update(q_arm=got[1], ik_error=err2, bridged=runs2)
            break
    return out


def arm_links(world: World) -> list[int]:
    """PyBullet link indices of the arm's own links (``panda_link1`` .. ``panda_link8``; the
    base, ``panda_link0``, is -1 and stands on the table, away from the objects)."""
    p, body = world.p, world.robot.body
    return [j for j in range(p.getNumJoints(body))
            if p.getJointInfo(body, j)[12].decode().startswith("panda_link")]


def arm_hits(world: World, q_arm: np.ndarray, hand: np.ndarray, steps,
             margin: float | None = None) -> list[int]:
    """The steps of ``steps`` at which an arm link (:func:`arm_links`, not the hand), put at
    ``q_arm[t]``, comes closer than ``margin`` to an object (PyBullet's closest points; nothing
    is simulated)."""
    margin = GRASP_MARGIN if margin is None else margin
    r, links = world.robot, arm_links(world)
    bodies = [o.body for o in world.objects.values()]
    out = []
    for t in steps:
        r.reset(q_arm[t], hand[t])
        if any(world.p.getClosestPoints(r.body, b, margin, linkIndexA=k)
               for b in bodies for k in links):
            out.append(int(t))
    return out


def grasped_object(world: World, q: np.ndarray, hand: np.ndarray) -> str:
    """The object nearest the hand (every robot link but the arm's) at joints ``q`` (7,) and hand
    ``hand`` (5,): the one a grasp there closes on."""
    r, arm = world.robot, set(arm_links(world))
    r.reset(q, hand)
    best, name = np.inf, None
    for n, o in world.objects.items():
        for c in world.p.getClosestPoints(r.body, o.body, 1.0):
            if c[3] not in arm and c[8] < best:
                best, name = c[8], n
    if name is None:
        raise ValueError("grasped_object: no object within 1 m of the hand")
    return name


def turn_about(poses: np.ndarray, pivot: np.ndarray, angle: float, end: int) -> np.ndarray:
    """Flange poses (T, 7) turned by ``angle`` [rad] about the vertical axis through ``pivot``
    (2,) [m], by minimum jerk from 0 at step 0 to the whole angle at step ``end`` (at least
    ``GUARD_RAMP`` steps) and after: the approach and grasp turned rigidly about the object, the
    transit blending into it from where the motion starts."""
    from tacpromp_torch.orientation import matrix_to_quaternion, quaternion_to_matrix
    T = len(poses)
    w = min_jerk(np.clip(np.arange(T) / max(end, GUARD_RAMP, 1), 0.0, 1.0)) * angle
    c, s = np.cos(w), np.sin(w)
    Rz = np.zeros((T, 3, 3))
    Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1.0
    out = poses.copy()
    rel = poses[:, :3].copy()
    rel[:, :2] -= pivot
    out[:, :3] = np.einsum("tij,tj->ti", Rz, rel)
    out[:, :2] += pivot
    R = quaternion_to_matrix(torch.as_tensor(poses[:, 3:]))
    q = matrix_to_quaternion(torch.as_tensor(Rz) @ R).numpy()
    q *= np.where((q * poses[:, 3:]).sum(1, keepdims=True) < 0, -1.0, 1.0)   # the same sign
    out[:, 3:] = q
    out[w == 0] = poses[w == 0]               # where nothing turns, exactly the input
    return out


def _grasp_solution(pose: np.ndarray, posture, seed: int) -> np.ndarray:
    """(7,) the IK solution of the flange pose ``pose`` (7,) nearest ``posture`` (None: the
    rest posture), as :func:`_track` solves a motion's grasp (the cheap first look of the
    grasp guard at a candidate)."""
    home = (torch.as_tensor(ARM_HOME) if posture is None
            else torch.as_tensor(posture, dtype=torch.float64))
    q, _ = inverse_kinematics(torch.as_tensor(pose[None]), home, restarts=24, seed=seed,
                              restart_scale=0.6, prefer=home, on_miss="nearest",
                              return_error=True)
    return q[0].numpy()


def _guard_grasp(world: World, poses, q_arm, hand, seed, start, start_blend,
                 start_connect: str = "fade", posture=None, static: bool = False,
                 bridges: bool = True, alternatives=(), late: bool = False) -> dict:
    """``execute(guard_grasp=True)``: {"info": ...} and, where another grasp posture or a turn
    cleared the arm, that motion's q_arm, ik_error, bridged runs and transit-guard info. The
    transit guard has already run on ``q_arm``; each candidate is tracked and guarded afresh:
    first the motion as inferred ending near each of ``alternatives`` (k, 7) (other grasp
    postures, e.g. the demonstrations' other IK branches), then the motion turned by each of
    ``GRASP_TURNS_DEG`` ending near ``posture``; the first that clears is kept."""
    T = len(poses)
    end = transit_end(poses[:, :3])
    steps = sorted(set(range(end, T, GUARD_EVERY)) | {T - 1})
    world.p.restoreState(world.state_id)
    hits = arm_hits(world, q_arm, hand, steps)
    info = {"arm_hits": hits[:3], "n_arm_hits": len(hits), "turn_deg": 0.0,
            "arm_cleared": not hits}
    out = {"info": info}
    if not hits:
        return out
    obj = grasped_object(world, q_arm[-1], hand[-1])
    info["pivot"] = obj
    pivot = np.asarray(world.objects[obj].base_position[:2], dtype=float)
    postures = [posture] + [np.asarray(a, dtype=float) for a in alternatives]
    candidates = [(0.0, k) for k in range(1, len(postures))] + \
        [(deg, 0) for deg in GRASP_TURNS_DEG]
    for deg, k in candidates:
        turned = turn_about(poses, pivot, np.radians(deg), end) if deg else poses
        if arm_hits(world, _grasp_solution(turned[-1], postures[k], seed)[None], hand[-1:],
                    [0]):
            continue          # its grasp posture alone is in an object: not worth tracking
        seen = {}
        q2, err2, runs2, failure, _ = _joint_path(turned, seed, start, start_blend, world,
                                                    start_connect, seen, postures[k])
        if q2 is None or failure is not None:
            continue
        if start is not None:
            q2[0] = start[0]
        if arm_hits(world, q2, hand, steps):
            continue          # in an object after the transit already (the transit guard
            #                   changes the transit only): not worth guarding
        guarded = _guard_transit(world, turned, q2, hand, seed, start, start_blend,
                                 start_connect, postures[k], static,
                                 seen.get("_track") if bridges else None, late)
        transit = guarded.pop("info")
        if not transit["cleared"]:
            continue
        q2 = guarded.get("q_arm", q2)
        if "ik_error" in guarded:
            err2, runs2 = guarded["ik_error"], guarded["bridged"]
        if arm_hits(world, q2, hand, steps):
            continue
        info.update(turn_deg=deg, posture=k, arm_cleared=True)
        out.update(q_arm=q2, ik_error=err2, bridged=runs2, transit=transit)
        break
    return out


def _miss_text(err: np.ndarray) -> str:
    """What the IK missed a waypoint by, from its (2,) [m, rad] error (inf: no track got there)."""
    if not np.isfinite(err).all():
        return "no IK track reaches it (joint limits respected)"
    return f"IK error {err[0] * 1000:.1f} mm / {err[1]:.3f} rad (joint limits respected)"


def _check_target(world: World, target: str) -> str | None:
    """None if the robot presses on ``target``, else which object it holds instead."""
    fmin = 2 * world.scene.success.min_finger_force
    force = {name: sum(world.contacts_with(name).values()) for name in world.objects}
    if force[target] >= fmin:
        return None
    other = max(force, key=force.get)
    if force[other] >= fmin:
        return f"held the {other}, not the {target}"
    return f"{target} not held"


def _first_moved(world: World, object_pose: np.ndarray, dist: float = 0.01,
                 angle: float = np.radians(10.0)) -> dict[str, int]:
    """{object: the first step it had moved ``dist`` [m] or turned ``angle`` [rad] from where
    the rollout found it} for the objects that did (where a failure began)."""
    out = {}
    for k, name in enumerate(world.objects):
        pose = object_pose[:, 7 * k:7 * k + 7]
        d = np.linalg.norm(pose[:, :3] - pose[:1, :3], axis=1)
        turn = 2 * np.arccos(np.clip(np.abs(pose[:, 3:] @ pose[0, 3:]), 0.0, 1.0))
        moved = np.flatnonzero((d > dist) | (turn > angle))
        if len(moved):
            out[name] = int(moved[0])
    return out


def _runs(steps: np.ndarray) -> list[tuple[int, int]]:
    """Consecutive runs [a, b) of the sorted indices ``steps``."""
    runs = []
    for t in steps:
        t = int(t)
        if runs and runs[-1][1] == t:
            runs[-1] = (runs[-1][0], t + 1)
        else:
            runs.append((t, t + 1))
    return runs


def _track(poses: np.ndarray, seed: int, tries: int = 6, retries: int = 0, start=None,
           posture=None) -> tuple[np.ndarray, np.ndarray]:
    """Waypoint IK of ``poses`` (T, 7), warm-started waypoint by waypoint, best effort.

    Returns joints (T, 7) and each waypoint's IK miss (T, 2) [m, rad]. The IK branch is chosen at
    the end: the last pose (the grasp) is solved from the rest posture and the path tracked
    backwards to the start. If that misses a waypoint, forwards from several solutions of the
    first pose, each given up at its first miss; where the backward track lost the start of the
    path, the farthest of these gives the start. The first track that reaches every waypoint is
    returned, else the one that reaches the grasp and loses (misses by more than
    ``IK_GIVE_UP_*``) the fewest waypoints, then misses fewest: on the backward track a
    waypoint out of reach (joint limits) is approached as near as the IK gets, as a Cartesian
    controller would.

    The grasp posture is the solution nearest the rest posture among those that reach the grasp
    to 1 mm / 0.01 rad, or where none does, to the path's tolerance (a posterior mean may lie a
    few degrees outside what the joint limits allow even where every demonstration reached its
    own). ``retries`` (restarts around a stuck waypoint, see ``inverse_kinematics``) are off by
    default: what they find may lie on another branch, which the arm would swing to within one
    step (2.2 rad, measured on a multi_object test motion). ``posture`` (7,): the grasp
    posture to stay near instead of the rest posture (see :func:`execute`)."""
    kw = dict(margin=0.0, tol_pos=IK_TOL_POS, tol_rot=IK_TOL_ROT, retries=retries,
              on_miss="nearest", return_error=True, seed=seed)
    best = None

    def consider(q, err):
        """Keep the track that reaches the grasp, then loses fewest waypoints, misses fewest."""
        nonlocal best
        err = err.numpy()
        lost = np.flatnonzero((err > _GIVE_UP).any(axis=1))
        miss = err / _TOL
        key = (bool(len(lost)) and lost[-1] == len(err) - 1, len(lost),
               int((miss > 1).any(axis=1).sum()), float(np.nan_to_num(miss, posinf=1e30).max()))
        if best is None or key < best[0]:
            best = (key, q.numpy().copy(), err.copy())
        return key[2] == 0

    if start is not None:
        # from where the robot stands, forward on its own branch: kept if it reaches everything
        q_s, e_s = inverse_kinematics(torch.as_tensor(poses), torch.as_tensor(start), **kw)
        if consider(q_s, e_s) and (posture is None or
                                   np.abs(q_s[-1].numpy() - posture).max() <= POSTURE_TOL):
            return best[1], best[2]
    # the branch nearest the rest posture, as the demonstrator picks its grasp posture (or
    # nearest the posture asked for)
    home = (torch.as_tensor(ARM_HOME) if posture is None
            else torch.as_tensor(posture, dtype=torch.float64))
    grasp = dict(restarts=24, seed=seed, restart_scale=0.6, prefer=home, on_miss="nearest",
                 return_error=True)
    qT, eT = inverse_kinematics(torch.as_tensor(poses[-1:]), home, **grasp)
    if not bool((eT <= torch.tensor([1e-3, 1e-2], dtype=eT.dtype)).all()):
        # not reached to 1 mm / 0.01 rad (the joint limits): among those within the path's
        # tolerance instead
        qT, _ = inverse_kinematics(torch.as_tensor(poses[-1:]), home, tol_pos=IK_TOL_POS,
                                   tol_rot=IK_TOL_ROT, **grasp)
    qT = qT[0]
    q_b, e_b = inverse_kinematics(torch.as_tensor(poses[::-1].copy()), qT, **kw)
    q_b, e_b = q_b.flip(0), e_b.flip(0)
    if consider(q_b, e_b):
        return best[1], best[2]
    forward = None            # (waypoints reached, joints, errors) of the farthest forward track
    for k in range(tries):    # these stop at their first miss
        q0 = inverse_kinematics(torch.as_tensor(poses[:1]), torch.as_tensor(ARM_HOME),
                                restarts=8 * k, seed=seed + k, on_miss="nearest")[0]
        q_f, e_f = inverse_kinematics(torch.as_tensor(poses), q0, **{**kw, "on_miss": "stop"})
        if consider(q_f, e_f):
            return best[1], best[2]
        reached = int(torch.isfinite(e_f[:, 0]).sum())
        if forward is None or reached > forward[0]:
            forward = (reached, q_f, e_f)
    # the backward track lost the start of the path (it never found its way back after a stretch
    # out of reach): the start from the farthest forward track, if a lost stretch is left
    # between the two to bridge
    lost_b = (e_b.numpy() > _GIVE_UP).any(axis=1)
    if forward is not None and lost_b[0]:
        b0 = int(np.argmin(lost_b)) if not lost_b.all() else len(lost_b)
        s = forward[0]
        if 0 < s < b0:
            consider(torch.cat([forward[1][:s], q_b[s:]]), torch.cat([forward[2][:s], e_b[s:]]))
    return best[1], best[2]
