"""The typed scene config: everything scene-specific the world is built and scripted from.

A scene file (the ``scene`` config group of an application, e.g. ``conf/scene/hardness.yaml``)
is a tree of plain values; :meth:`SceneConfig.from_dict` checks it against the dataclasses below
(an unknown key, a missing one or a wrong type raises ``ValueError`` naming the key, e.g.
``scene.hand.max_torque: expected a number, got 'abc'``) and :meth:`SceneConfig.to_dict` gives a
plain tree back. The defaults written here are the only ones: a key left out of a scene file
takes them. Lengths in metres, angles in degrees unless named ``_rad``, stiffness in N/m.
"""
from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Optional

Range = tuple[float, float]          # [lo, hi], drawn uniformly (lo == hi: fixed)
IntRange = tuple[int, int]
# how an execution started where the robot stands gets into the motion (sim.executor.execute)
START_CONNECTS = ("fade", "nullspace")


def _config(cls):
    return dataclass(frozen=True, kw_only=True)(cls)


@_config
class PhysicsConfig:
    rate_hz: float                      # physics rate [Hz]
    substeps: int                       # physics steps per recorded step
    solver_iterations: int = 50
    gravity: float = -9.81              # [m/s^2] along z


@_config
class HandConfig:
    max_torque: float                   # [Nm] force limit of every finger joint's position motor
    pad_friction: float                 # lateral friction of the fingertip pads
    thumb_factor: float = 1.0           # the thumb's motors are this much stronger
    actuator_torque: Optional[float] = None   # [Nm] stall torque of each actuator's servo, shared
                                              # over its coupled joints (sim/robot.py); None:
                                              # every joint's motor has max_torque
    servo_gain: float = 0.2             # position gain of the finger joints' motors
    pad_stiffness: Optional[float] = None     # [N/m] contact stiffness of the pads; None: rigid
    pad_damping: Optional[float] = None       # [N s/m] with pad_stiffness
    servo_stiffness: Optional[float] = None   # [Nm/rad] each actuator's stiffness below stall:
                                              # its motors push with at most stiffness x the
                                              # position error (shared over the coupled joints;
                                              # updated every physics step), up to their torque
                                              # limits; None: stiff position motors
    servo_floor: Optional[float] = None       # with servo_stiffness: the share of the torque
                                              # limit the motors may always push with (holds
                                              # the fingers against their weight); None: 0.1
    servo_damping: Optional[float] = None     # [Nm s/rad] with servo_stiffness: the servos are
                                              # torque-controlled PD springs (every physics step
                                              # tau = K e - D e', up to the stall torque; no
                                              # PyBullet motor); None: the force-limit spring
    phalanx_stiffness: Optional[float] = None  # [N/m] contact stiffness of the other finger
                                              # links (a rubber skin); None: rigid
    phalanx_damping: Optional[float] = None   # [N s/m] with phalanx_stiffness
    finger_armature: Optional[float] = None   # [kg m^2] the gear train's reflected inertia,
                                              # added to every finger link's inertia; None: 0

    def __post_init__(self):
        if self.pad_stiffness is not None and self.pad_damping is None:
            raise ValueError("hand: a pad_stiffness needs a pad_damping")
        if self.phalanx_stiffness is not None and self.phalanx_damping is None:
            raise ValueError("hand: a phalanx_stiffness needs a phalanx_damping")
        if self.actuator_torque is not None and self.actuator_torque <= 0:
            raise ValueError(f"hand.actuator_torque must be > 0, got {self.actuator_torque}")
        if self.servo_stiffness is not None and self.servo_stiffness <= 0:
            raise ValueError(f"hand.servo_stiffness must be > 0, got {self.servo_stiffness}")
        if self.servo_floor is not None and not 0.0 <= self.servo_floor <= 1.0:
            raise ValueError(f"hand.servo_floor must be in [0, 1], got {self.servo_floor}")
        if self.servo_damping is not None and (self.servo_stiffness is None
                                               or self.servo_damping < 0):
            raise ValueError("hand.servo_damping needs a servo_stiffness and must be >= 0, "
                             f"got {self.servo_damping}")
        if self.finger_armature is not None and self.finger_armature < 0:
            raise ValueError(f"hand.finger_armature must be >= 0, got {self.finger_armature}")
        if not 0.0 < self.servo_gain <= 1.0:
            raise ValueError(f"hand.servo_gain must be in (0, 1], got {self.servo_gain}")


@_config
class TableConfig:
    centre: tuple[float, float]         # (x, y) of the table's middle
    half_extents: tuple[float, float, float]


@_config
class PedestalConfig:
    size: tuple[float, float, float]    # a static box stand under the object


@_config
class PartConfig:
    """One primitive part of an object; parts stack up along the object's z axis.

    ``frustum`` (radius_bottom, radius_top, height), ``cylinder`` (radius, height), ``box``
    (size) or ``sphere`` (radius). ``axis: x`` lays a frustum or cylinder along the object's x
    axis. A section may be elliptic (``aspect``: y radius / x radius), D-shaped (``flat_x`` /
    ``flat_y``: cut flat at this fraction of the radius, negative for the -x / -y side) and the
    body may lean (``lean_x``: its top end shifted this much along x [m]).
    """

    name: str
    shape: str
    radius: Optional[float] = None
    radius_bottom: Optional[float] = None
    radius_top: Optional[float] = None
    height: Optional[float] = None
    size: Optional[tuple[float, float, float]] = None
    axis: str = "z"
    sides: int = 24
    aspect: float = 1.0
    flat_x: Optional[float] = None
    flat_y: Optional[float] = None
    lean_x: float = 0.0
    mass: Optional[float] = None        # [kg]; parts without one share the rest by height
    stiffness: Optional[float] = None   # contact stiffness (compliant part), with ``damping``
    damping: Optional[float] = None
    friction: Optional[float] = None    # default: the object's
    rgba: tuple[float, float, float, float] = (0.6, 0.6, 0.6, 1.0)

    def __post_init__(self):
        if self.shape not in ("frustum", "cylinder", "box", "sphere"):
            raise ValueError(f"unknown part shape {self.shape!r}")
        if self.axis not in ("x", "z"):
            raise ValueError(f"part {self.name!r}: axis must be 'x' or 'z', not {self.axis!r}")
        if self.stiffness is not None and self.damping is None:
            raise ValueError(f"part {self.name!r}: a stiffness needs a damping")

    @property
    def horizontal(self) -> bool:
        return self.axis == "x"


@_config
class ObjectConfig:
    name: str
    position: tuple[float, float]       # (x, y) of the bottom centre
    mass: float                         # [kg] of the whole object
    parts: tuple[PartConfig, ...]
    pedestal: Optional[PedestalConfig] = None
    fixed: bool = False                 # clamped to its stand (a static body)
    friction: float = 0.8
    yaw_deg: float = 0.0


@_config
class InitialPoseConfig:
    """Ranges of the random initial pose (paper Appendix C): flange position [m], quaternion
    components (normalised after drawing), and the hand (a share of every actuator's range)."""

    x: Range
    y: Range
    z: Range
    qw: Range
    qx: Range
    qy: Range
    qz: Range
    hand: Range


@_config
class TimingConfig:
    """Recorded steps of each phase, drawn uniformly per demonstration."""

    transit: IntRange
    approach: IntRange
    close: IntRange
    hold: IntRange


@_config
class SuccessConfig:
    max_displacement: float             # [m] an object moved farther has been displaced
    max_tilt_deg: float                 # an object tilted more has been knocked over
    min_finger_force: float             # [N] a fingertip of the pattern presses at least this


@_config
class CloseConfig:
    """Final actuator commands [rad] of a grasp, drawn in these ranges (0 = left open)."""

    thumb_flexion: Range
    thumb_abduction: Range
    index_flexion: Range
    middle_flexion: Range
    ring_little_flexion: Range


@_config
class InteractionConfig:
    """A grasp: the part grasped, the palm's axes in the object frame at the nominal grasp
    (``palm_x``: back of the palm, the grasping side is -x; ``palm_z``: across the palm, index
    side), the grasp centre in the palm frame, the variations drawn per demo and the hand."""

    name: str
    object: str
    part: str
    palm_x: tuple[float, float, float]
    palm_z: tuple[float, float, float]
    grasp_centre: tuple[float, float, float]
    standoff: Range                     # pre-grasp distance along the palm normal
    preshape: tuple[float, float, float, float, float]   # hand during the transit
    close: CloseConfig
    along: Range = (0.0, 0.0)           # grasp point along the part's axis, from its middle
    shift: Range = (0.0, 0.0)           # grasp centre shift along the fingers (palm y)
    depth: Range = (0.0, 0.0)           # grasp centre shift along the palm normal
    yaw: float = 0.0                    # +- rotation of the approach about the object axis
    tilt: float = 0.0                   # +- tilt of the palm


@_config
class PlacementConfig:
    """Offsets of every object from its nominal pose, drawn per demonstration: ``x``, ``y`` [m]
    and ``yaw_deg`` uniform in [lo, hi]; or, with ``distance`` [lo, hi] [m], the planar offset
    at a distance drawn uniformly in that range in a uniformly drawn direction (``x`` and ``y``
    then stay at 0). A draw whose objects (or stands) would touch is drawn again."""

    x: Range = (0.0, 0.0)
    y: Range = (0.0, 0.0)
    yaw_deg: Range = (0.0, 0.0)
    distance: Optional[Range] = None

    def __post_init__(self):
        for key in ("x", "y", "yaw_deg") + (("distance",) if self.distance is not None else ()):
            lo, hi = getattr(self, key)
            if lo > hi:
                raise ValueError(f"{key}: lo {lo} > hi {hi}")
        if self.distance is not None:
            if self.distance[0] < 0:
                raise ValueError(f"distance: must be >= 0, got {list(self.distance)}")
            if self.x != (0.0, 0.0) or self.y != (0.0, 0.0):
                raise ValueError("distance replaces x and y: leave them at [0, 0]")


@_config
class MocapConfig:
    """The motion-capture measurement of the placement recorded as the demo's context: the
    true planar pose plus Gaussian noise of these standard deviations."""

    position: float = 0.001             # [m] on x and on y
    yaw_deg: float = 0.5

    def __post_init__(self):
        if self.position < 0 or self.yaw_deg < 0:
            raise ValueError(f"noise must be >= 0, got position {self.position}, "
                             f"yaw_deg {self.yaw_deg}")


@_config
class SceneConfig:
    name: str
    physics: PhysicsConfig
    hand: HandConfig
    table: TableConfig
    objects: tuple[ObjectConfig, ...]
    initial_pose: InitialPoseConfig
    timing: TimingConfig
    success: SuccessConfig
    interactions: tuple[InteractionConfig, ...]
    n_test: int = 10                    # demonstrations of the test split
    path_bump: float = 0.0              # max sideways excursion of the transit path [m]
    path_lift: float = 0.0              # the transit arcs this much over the straight line [m]
    turn_share: float = 1.0             # the transit turns the hand in this share of it
    joint_bump: float = 0.15            # random offset of a joint-space transit [rad]
    check_noisy: bool = False           # execute() judges the grasp on the noisy reading
    placement: Optional[PlacementConfig] = None        # objects moved in every demo (None: fixed)
    test_placement: Optional[PlacementConfig] = None   # the test split's (None: ``placement``)
    mocap: MocapConfig = MocapConfig()                 # noise of the measured placement

    def split_placement(self, split: str) -> Optional[PlacementConfig]:
        """The placement of the demos of ``split`` ("train" or "test"); None: nominal poses."""
        if split == "test" and self.test_placement is not None:
            return self.test_placement
        return self.placement

    @property
    def moved(self) -> bool:
        """Whether any split moves the objects (its demos then carry placement context)."""
        return self.placement is not None or self.test_placement is not None

    def __post_init__(self):
        objects = {o.name: o for o in self.objects}
        for inter in self.interactions:
            if inter.object not in objects:
                raise ValueError(f"scene.interactions {inter.name!r}: unknown object "
                                 f"{inter.object!r}")
            if inter.part not in [q.name for q in objects[inter.object].parts]:
                raise ValueError(f"scene.interactions {inter.name!r}: object {inter.object!r} "
                                 f"has no part {inter.part!r}")

    @classmethod
    def from_dict(cls, d: Mapping) -> "SceneConfig":
        """The config of a plain tree (a dict, or any mapping such as a Hydra config)."""
        return _build(cls, d, "scene")

    @classmethod
    def coerce(cls, scene) -> "SceneConfig":
        """``scene`` itself if it is a SceneConfig, else :meth:`from_dict` of it."""
        return scene if isinstance(scene, cls) else cls.from_dict(scene)

    def to_dict(self) -> dict:
        """A plain tree (dicts, lists, numbers, strings); keys left at None are left out."""
        return _plain(self)


# ---- conversion ------------------------------------------------------------------------------
def _describe(v) -> str:
    return repr(v) if isinstance(v, str) else f"{v!r} ({type(v).__name__})"


def _convert(tp, v, key: str):
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if v is None:
            return None
        return _convert(next(a for a in args if a is not type(None)), v, key)
    if dataclasses.is_dataclass(tp):
        return _build(tp, v, key)
    if origin is tuple:
        if isinstance(v, (str, bytes, Mapping)) or not hasattr(v, "__iter__"):
            raise ValueError(f"{key}: expected a list, got {_describe(v)}")
        v = list(v)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], x, f"{key}[{i}]") for i, x in enumerate(v))
        if len(v) != len(args):
            raise ValueError(f"{key}: expected {len(args)} values, got {len(v)}")
        return tuple(_convert(a, x, f"{key}[{i}]") for i, (a, x) in enumerate(zip(args, v)))
    if tp is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"{key}: expected a number, got {_describe(v)}")
        return float(v)
    if tp is int:
        if isinstance(v, bool) or not (isinstance(v, int) or
                                       (isinstance(v, float) and v.is_integer())):
            raise ValueError(f"{key}: expected an integer, got {_describe(v)}")
        return int(v)
    if tp is bool:
        if not isinstance(v, bool):
            raise ValueError(f"{key}: expected true or false, got {_describe(v)}")
        return v
    if tp is str:
        if not isinstance(v, str):
            raise ValueError(f"{key}: expected a string, got {_describe(v)}")
        return v
    raise TypeError(f"{key}: unsupported config type {tp!r}")


def _build(cls, d, key: str):
    if not isinstance(d, Mapping):
        raise ValueError(f"{key}: expected a mapping, got {_describe(d)}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = [k for k in d if k not in fields]
    if unknown:
        raise ValueError(f"{key}.{unknown[0]}: unknown key (known: {', '.join(fields)})")
    kw = {}
    for name, f in fields.items():
        if name in d and d[name] is not None:
            kw[name] = _convert(hints[name], d[name], f"{key}.{name}")
        elif f.default is dataclasses.MISSING:
            raise ValueError(f"{key}.{name}: missing")
    try:
        return cls(**kw)
    except ValueError as e:          # a check of __post_init__: name where it failed
        if str(e).startswith(key):
            raise
        raise ValueError(f"{key}: {e}") from None


def _plain(v):
    if dataclasses.is_dataclass(v):
        return {f.name: _plain(getattr(v, f.name)) for f in dataclasses.fields(v)
                if getattr(v, f.name) is not None}
    if isinstance(v, tuple):
        return [_plain(x) for x in v]
    return v


__all__ = ["SceneConfig", "PhysicsConfig", "HandConfig", "TableConfig", "PedestalConfig",
           "PartConfig", "ObjectConfig", "InitialPoseConfig", "TimingConfig", "SuccessConfig",
           "CloseConfig", "InteractionConfig", "PlacementConfig", "MocapConfig"]
