"""The paper's scenes built in PyBullet from a :class:`sim.config.SceneConfig`.

A :class:`World` is one PyBullet DIRECT client holding the floor, a table, the robot and the
scene's objects. Objects are made of primitive parts (frustum, cylinder, box, sphere) stacked
along their vertical axis; a part with ``stiffness`` is made compliant with
``changeDynamics(contactStiffness, contactDamping)`` (a linear spring). :meth:`World.reset`
goes back with ``restoreState`` to the state saved right after building; that leaves solver
state behind, so a demonstration that must not depend on what the client simulated before runs
in a freshly built world (:mod:`sim.record` does).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pybullet as pb
from pybullet_utils.bullet_client import BulletClient

from .config import ObjectConfig, PartConfig, SceneConfig
from .robot import ARM_PARK, Robot


class Client(BulletClient):
    """PyBullet's ``BulletClient`` that binds each pybullet function to its client once.

    ``BulletClient.__getattr__`` looks the name up in ``pybullet``, asks ``inspect.isbuiltin``
    and makes a new ``functools.partial`` on every call, ~10 us: a demonstration's rollout calls
    pybullet ~16,000 times (the arm and finger commands, the sensors' contact reads). Here the
    bound function is kept on the instance at its first use, so later calls find it directly:
    the same functions with the same client id, the same results."""

    def __getattr__(self, name):
        attribute = super().__getattr__(name)
        if name != "disconnect":
            self.__dict__[name] = attribute
        return attribute


def frustum_mesh(r_bottom: float, r_top: float, height: float, n: int = 24, phase: float = 0.0):
    """Vertices and triangle indices of a closed frustum centred on its axis (z), z in +-h/2."""
    verts = []
    for z, r in ((-height / 2, r_bottom), (height / 2, r_top)):
        for k in range(n):
            a = 2 * math.pi * k / n + phase
            verts.append([r * math.cos(a), r * math.sin(a), z])
    verts += [[0, 0, -height / 2], [0, 0, height / 2]]
    idx = []
    cb, ct = 2 * n, 2 * n + 1
    for k in range(n):
        k2 = (k + 1) % n
        idx += [k, k2, n + k2, k, n + k2, n + k]      # side
        idx += [cb, k2, k]                             # bottom
        idx += [ct, n + k, n + k2]                     # top
    return verts, idx


def part_shapes(p, part: PartConfig) -> tuple[int, int]:
    """(collision, visual) shape ids of one part, centred at its own middle.

    A part with ``axis: x`` lies horizontally along the object's x axis (its "bottom" radius at
    the root, -x), otherwise it stands along z.
    """
    kind = part.shape
    rgba = list(part.rgba)
    if kind in ("frustum", "cylinder"):
        rb = part.radius_bottom if kind == "frustum" else part.radius
        rt = part.radius_top if kind == "frustum" else part.radius
        n = part.sides
        v, i = frustum_mesh(rb, rt, part.height, n, math.pi / n if part.horizontal else 0.0)
        for ax, f in ((0, part.flat_x), (1, part.flat_y)):   # a D-shaped section: cut flat at
            if f is not None:                      # f x the ring radius (f < 0: the -x/-y side)
                v = [[*u[:ax], max(u[ax], f * r) if f < 0 else min(u[ax], f * r), *u[ax + 1:]]
                     for u, r in zip(v, [rb] * n + [rt] * n + [rb, rt])]
        lean = part.lean_x                              # a leaning body: its top end shifted
        v = [[a + lean * (c > 0), b, c] for a, b, c in v]   # this much along x [m]
        v = [[a, b * part.aspect, c] for a, b, c in v]   # elliptic section: y radius = aspect x r
        if part.horizontal:
            v = [[c, b, -a] for a, b, c in v]
        col = p.createCollisionShape(p.GEOM_MESH, vertices=v)
        vis = p.createVisualShape(p.GEOM_MESH, vertices=v, indices=i, rgbaColor=rgba)
    elif kind == "box":
        he = [s / 2 for s in part.size]
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=he)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=he, rgbaColor=rgba)
    else:
        col = p.createCollisionShape(p.GEOM_SPHERE, radius=part.radius)
        vis = p.createVisualShape(p.GEOM_SPHERE, radius=part.radius, rgbaColor=rgba)
    return col, vis


def part_height(part: PartConfig) -> float:
    """Vertical extent of a part."""
    if part.shape == "box":
        return part.size[2]
    if part.shape == "sphere":
        return 2.0 * part.radius
    if part.horizontal:
        return 2.0 * (part.radius_bottom if part.radius_bottom is not None else part.radius)
    return part.height


def part_layout(parts: list[PartConfig]) -> list[np.ndarray]:
    """Centre of every part in the object frame (origin at the bottom centre): vertical parts
    stack up along z, a horizontal part lies on the top of the stack, its root on the axis."""
    centres, z = [], 0.0
    for k, q in enumerate(parts):
        h = part_height(q)
        if q.horizontal and k == 0:            # a lying object: centred on its position
            centres.append(np.array([0.0, 0.0, h / 2]))
        elif q.horizontal:
            centres.append(np.array([q.height / 2, 0.0, z + h / 2]))
        else:
            centres.append(np.array([0.0, 0.0, z + h / 2]))
        z += h
    return centres


@dataclass
class SceneObject:
    name: str
    body: int
    base_position: np.ndarray       # where the object's bottom centre stands
    yaw: float
    part_names: list[str]
    part_centres: list[np.ndarray]  # each part's middle in the object frame (bottom centre = 0)
    part_axes: list[np.ndarray]     # each part's axis in the object frame
    cfg: ObjectConfig

    def part_link(self, part: str) -> int:
        return self.part_names.index(part) - 1      # base is -1, then links 0, 1, ...


@dataclass
class World:
    """One PyBullet client with table, robot and the objects of the scene ``scene``."""

    scene: SceneConfig
    p: Client
    robot: Robot
    objects: dict[str, SceneObject]
    table_top: float
    dt: float
    substeps: int
    state_id: int = -1
    extra: dict = field(default_factory=dict)

    @classmethod
    def build(cls, scene: SceneConfig | dict) -> "World":
        """A new PyBullet DIRECT client with the world of ``scene`` (a SceneConfig or its dict)."""
        scene = SceneConfig.coerce(scene)
        p = Client(pb.DIRECT)
        phys = scene.physics
        rate = phys.rate_hz
        p.setPhysicsEngineParameter(fixedTimeStep=1.0 / rate, numSubSteps=0,
                                    numSolverIterations=phys.solver_iterations,
                                    deterministicOverlappingPairs=1)
        p.setGravity(0, 0, phys.gravity)
        # the robot first: contact friction directions depend on the order bodies are created
        robot = Robot.load(p, finger_effort=scene.hand.max_torque,
                           thumb_factor=scene.hand.thumb_factor, hand=scene.hand)
        plane = p.createMultiBody(0, p.createCollisionShape(p.GEOM_PLANE),
                                  p.createVisualShape(p.GEOM_PLANE, rgbaColor=[0.9, 0.9, 0.9, 1]))
        t = scene.table
        he = list(t.half_extents)
        centre = [t.centre[0], t.centre[1], he[2]]
        table = p.createMultiBody(0, p.createCollisionShape(p.GEOM_BOX, halfExtents=he),
                                  p.createVisualShape(p.GEOM_BOX, halfExtents=he,
                                                      rgbaColor=[0.55, 0.42, 0.3, 1]),
                                  basePosition=centre)
        p.changeDynamics(table, -1, lateralFriction=0.8)
        table_top = 2 * he[2]
        objects = {}
        static = [table]
        for o in scene.objects:
            base = table_top
            if o.pedestal is not None:          # a static stand under the object
                he_p = [v / 2 for v in o.pedestal.size]
                static.append(p.createMultiBody(
                    0, p.createCollisionShape(p.GEOM_BOX, halfExtents=he_p),
                    p.createVisualShape(p.GEOM_BOX, halfExtents=he_p, rgbaColor=[0.4, 0.4, 0.42, 1]),
                    basePosition=[o.position[0], o.position[1], table_top + he_p[2]]))
                p.changeDynamics(static[-1], -1, lateralFriction=0.8)
                base = table_top + 2 * he_p[2]
            objects[o.name] = _make_object(p, o, base)
        world = cls(scene, p, robot, objects, table_top, 1.0 / rate, phys.substeps,
                    extra={"plane": plane, "table": table, "static": static})
        robot.reset(ARM_PARK, np.zeros(5))
        world.settle()
        world.state_id = p.saveState()
        return world

    def settle(self, steps: int = 60) -> None:
        self.robot.command_arm(self.robot.arm_state()[0])
        for _ in range(steps):
            self.p.stepSimulation()

    def reset(self, arm_q=None, hand=None) -> None:
        """Back to the state saved after building, the robot teleported to ``arm_q``, ``hand``."""
        self.p.restoreState(self.state_id)
        if arm_q is not None:
            self.robot.reset(arm_q, np.zeros(5) if hand is None else hand)
            self.robot.command_arm(arm_q)
            self.robot.command_hand(np.zeros(5) if hand is None else hand)

    def close(self) -> None:
        try:
            self.p.disconnect()
        except Exception:
            pass

    # ---- object bookkeeping ------------------------------------------------------------------
    def object_poses(self) -> np.ndarray:
        """(7 * n_objects,) base position + quaternion (w, x, y, z) of every object."""
        out = []
        for o in self.objects.values():
            pos, q = self.p.getBasePositionAndOrientation(o.body)
            out += [*pos, q[3], q[0], q[1], q[2]]
        return np.array(out)

    def object_displacement(self, name: str) -> tuple[float, float]:
        """(distance [m], tilt [rad]) of object ``name`` from where it was placed."""
        o = self.objects[name]
        pos, q = self.p.getBasePositionAndOrientation(o.body)
        R = np.array(self.p.getMatrixFromQuaternion(q)).reshape(3, 3)
        tilt = math.acos(min(1.0, max(-1.0, R[2, 2])))
        start = o.base_position + o.part_centres[0]
        return float(np.linalg.norm(np.array(pos) - start)), tilt

    def part_frame(self, obj: str, part: str, along: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """(centre point, rotation) of a part at its *placed* pose, shifted ``along`` its axis."""
        o = self.objects[obj]
        c, s = math.cos(o.yaw), math.sin(o.yaw)
        R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        k = o.part_names.index(part)
        point = o.base_position + R @ (o.part_centres[k] + along * o.part_axes[k])
        return point, R

    def contacts_with(self, obj: str) -> dict[str, float]:
        """Summed normal force [N] on object ``obj`` from robot links, by link name."""
        out: dict[str, float] = {}
        for c in self.p.getContactPoints(bodyA=self.robot.body, bodyB=self.objects[obj].body):
            link = c[3]
            name = self.p.getJointInfo(self.robot.body, link)[12].decode() if link >= 0 else "base"
            out[name] = out.get(name, 0.0) + c[9]
        return out


def _make_object(p, o: ObjectConfig, table_top: float) -> SceneObject:
    parts = list(o.parts)
    centres = part_layout(parts)
    shapes = [part_shapes(p, q) for q in parts]
    total_mass = o.mass
    given = {k: q.mass for k, q in enumerate(parts) if q.mass is not None}
    rest = [k for k in range(len(parts)) if k not in given]
    heights = [part_height(parts[k]) for k in rest]
    masses = [given.get(k, 0.0) for k in range(len(parts))]
    for k, h in zip(rest, heights):
        masses[k] = (total_mass - sum(given.values())) * h / sum(heights)
    if o.fixed:                         # clamped to its stand: a static body
        masses = [0.0] * len(parts)
    pos = np.array([o.position[0], o.position[1], table_top])
    yaw = math.radians(o.yaw_deg)
    quat = p.getQuaternionFromEuler([0, 0, yaw])
    n = len(parts) - 1
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    body = p.createMultiBody(
        baseMass=masses[0], baseCollisionShapeIndex=shapes[0][0],
        baseVisualShapeIndex=shapes[0][1], basePosition=(pos + R @ centres[0]).tolist(),
        baseOrientation=quat,
        linkMasses=masses[1:], linkCollisionShapeIndices=[s_[0] for s_ in shapes[1:]],
        linkVisualShapeIndices=[s_[1] for s_ in shapes[1:]],
        linkPositions=[(centres[k + 1] - centres[0]).tolist() for k in range(n)],
        linkOrientations=[[0, 0, 0, 1]] * n, linkInertialFramePositions=[[0, 0, 0]] * n,
        linkInertialFrameOrientations=[[0, 0, 0, 1]] * n, linkParentIndices=[0] * n,
        linkJointTypes=[p.JOINT_FIXED] * n, linkJointAxis=[[0, 0, 1]] * n)
    for k, q in enumerate(parts):
        link = k - 1
        kw = dict(lateralFriction=q.friction if q.friction is not None else o.friction,
                  spinningFriction=0.001, rollingFriction=0.0)
        if q.stiffness is not None:
            kw.update(contactStiffness=q.stiffness, contactDamping=q.damping)
        p.changeDynamics(body, link, **kw)
    axes = [np.array([1.0, 0, 0]) if q.horizontal else np.array([0, 0, 1.0]) for q in parts]
    return SceneObject(o.name, body, pos, yaw, [q.name for q in parts], centres, axes, o)


make_object = _make_object      # one object of a scene config built in a client (sim.placement)
