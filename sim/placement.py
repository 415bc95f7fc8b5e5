"""Objects moved from their nominal poses: drawn placements, the placed scene, its measurement.

A placement is, per object, the planar pose (x [m], y [m], yaw [rad]) of its bottom centre in
the world frame. :func:`draw` draws the offsets of a :class:`sim.config.PlacementConfig` from the
nominal poses of the scene (a draw whose objects or stands would touch is drawn again),
:func:`placed_scene` gives the scene config with the objects (and their stands) there, and
:func:`measure` adds the motion-capture noise of ``scene.mocap``. An object turns on its stand;
the stand moves with it and keeps its orientation.
"""
from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Mapping

import numpy as np

from .config import PlacementConfig, SceneConfig

MAX_DRAWS = 200         # placements drawn before giving up on a collision-free one
CLEARANCE = 0.01        # [m] objects and stands of different objects keep this far apart


def nominal(scene: SceneConfig) -> dict[str, np.ndarray]:
    """{object: (3,) its nominal planar pose (x, y, yaw [rad])} from the scene config."""
    return {o.name: np.array([o.position[0], o.position[1], math.radians(o.yaw_deg)])
            for o in scene.objects}


def _offset(cfg: PlacementConfig, rng) -> np.ndarray:
    if cfg.distance is not None:
        r = rng.uniform(*cfg.distance)
        a = rng.uniform(0.0, 2 * math.pi)
        dx, dy = r * math.cos(a), r * math.sin(a)
    else:
        dx, dy = rng.uniform(*cfg.x), rng.uniform(*cfg.y)
    return np.array([dx, dy, math.radians(rng.uniform(*cfg.yaw_deg))])


def placed_scene(scene: SceneConfig, poses: Mapping[str, np.ndarray]) -> SceneConfig:
    """``scene`` with every object named in ``poses`` (object -> (x, y, yaw [rad])) there."""
    unknown = set(poses) - {o.name for o in scene.objects}
    if unknown:
        raise ValueError(f"placement of unknown objects {sorted(unknown)}: the scene has "
                         f"{[o.name for o in scene.objects]}")
    objects = []
    for o in scene.objects:
        if o.name in poses:
            x, y, yaw = (float(v) for v in poses[o.name])
            o = dataclasses.replace(o, position=(x, y), yaw_deg=math.degrees(yaw))
        objects.append(o)
    return dataclasses.replace(scene, objects=tuple(objects))


def collisions(scene: SceneConfig, clearance: float = CLEARANCE) -> list[tuple[str, str]]:
    """Pairs of objects of ``scene`` whose bodies or stands come nearer than ``clearance``, on
    PyBullet's geometry of the objects and stands alone (no robot, nothing simulated)."""
    import pybullet as pb
    from pybullet_utils.bullet_client import BulletClient

    from .scenes import make_object
    p = BulletClient(pb.DIRECT)
    try:
        table_top = 2 * scene.table.half_extents[2]
        bodies = {}
        for o in scene.objects:
            base, own = table_top, []
            if o.pedestal is not None:          # as World.build places the stand
                he = [v / 2 for v in o.pedestal.size]
                own.append(p.createMultiBody(0, p.createCollisionShape(p.GEOM_BOX, halfExtents=he),
                                             basePosition=[o.position[0], o.position[1],
                                                           table_top + he[2]]))
                base = table_top + 2 * he[2]
            bodies[o.name] = own + [make_object(p, o, base).body]
        return [(a, b) for a, b in itertools.combinations(bodies, 2)
                if any(p.getClosestPoints(u, v, clearance)
                       for u in bodies[a] for v in bodies[b])]
    finally:
        p.disconnect()


def draw(scene: SceneConfig, cfg: PlacementConfig, rng, max_draws: int = MAX_DRAWS
         ) -> dict[str, np.ndarray]:
    """{object: (3,) true planar pose} with offsets drawn from ``cfg`` for every object, redrawn
    until no two objects (or their stands) come within ``CLEARANCE`` (:func:`collisions`)."""
    base = nominal(scene)
    for _ in range(max_draws):
        poses = {name: pose + _offset(cfg, rng) for name, pose in base.items()}
        if len(poses) < 2 or not collisions(placed_scene(scene, poses)):
            return poses
    raise RuntimeError(f"no collision-free placement of {list(base)} in {max_draws} draws")


def measure(scene: SceneConfig, poses: Mapping[str, np.ndarray], rng) -> dict[str, np.ndarray]:
    """The poses as motion capture measures them: + N(0, mocap.position^2) on x and y and
    + N(0, mocap.yaw_deg^2) on the yaw."""
    sd = np.array([scene.mocap.position, scene.mocap.position, math.radians(scene.mocap.yaw_deg)])
    return {name: np.asarray(p, dtype=float) + sd * rng.normal(size=3)
            for name, p in poses.items()}


# dataset arrays of a demo's placement (constant (T, 3) rows: data.py keeps (T, c) arrays)
def context_array(name: str) -> str:
    """The dataset array of object ``name``'s measured planar pose (the demo's context)."""
    return f"context_{name}"


def truth_array(name: str) -> str:
    """The dataset array of object ``name``'s true planar pose (for the executor)."""
    return f"placement_{name}"


def demo_placement(arrays: Mapping[str, np.ndarray], scene: SceneConfig, measured: bool = False
                   ) -> dict[str, np.ndarray] | None:
    """{object: (3,)} true (or ``measured``) planar poses recorded in a demo's ``arrays``; None
    if it records none (a demo of a fixed scene)."""
    key = context_array if measured else truth_array
    if not all(key(o.name) in arrays for o in scene.objects):
        return None
    return {o.name: np.asarray(arrays[key(o.name)], dtype=float)[0] for o in scene.objects}


__all__ = ["nominal", "placed_scene", "collisions", "draw", "measure", "context_array",
           "truth_array", "demo_placement"]
