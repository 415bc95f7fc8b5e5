"""Pictures of the simulated world without a display: PyBullet DIRECT mode, TinyRenderer.

- :func:`render_world` draws the current state of a :class:`sim.scenes.World`;
- :func:`render_png` draws step ``step`` of a recorded demo or an execution: the robot is posed
  from ``arm_joints`` and the hand from ``hand_measured`` (or ``hand``), the objects from
  ``object_pose`` when recorded (else where they were placed);
- :func:`render_gif` writes a whole run as a GIF (or an MP4 when the name ends in .mp4 and
  imageio's ffmpeg plugin is installed).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from tacpromp_torch.orientation import wxyz_to_xyzw

from .config import SceneConfig
from .scenes import World

DEFAULT_CAMERA = {"distance": 0.55, "yaw": 60.0, "pitch": -30.0}


def render_world(world: World, size=(480, 360), target=None, distance=None, yaw=None,
                 pitch=None, eye=None) -> np.ndarray:
    """(H, W, 3) uint8 image of ``world`` now. The camera looks at ``target`` (default: the
    middle of the objects) from ``eye`` if given, else from ``distance``, ``yaw``, ``pitch``."""
    p = world.p
    if target is None:
        pts = [p.getBasePositionAndOrientation(o.body)[0] for o in world.objects.values()]
        target = np.mean(pts, axis=0) + np.array([0.0, 0.0, 0.05])
    cam = dict(DEFAULT_CAMERA)
    cam.update({k: v for k, v in (("distance", distance), ("yaw", yaw), ("pitch", pitch))
                if v is not None})
    w, h = size
    if eye is not None:
        view = p.computeViewMatrix([float(x) for x in eye], [float(x) for x in target], [0, 0, 1])
    else:
        view = p.computeViewMatrixFromYawPitchRoll([float(x) for x in target], cam["distance"],
                                                   cam["yaw"], cam["pitch"], 0.0, 2)
    proj = p.computeProjectionMatrixFOV(50.0, w / h, 0.02, 5.0)
    _, _, rgb, _, _ = p.getCameraImage(w, h, view, proj, renderer=p.ER_TINY_RENDERER,
                                       lightDirection=[0.4, -0.6, 1.0], shadow=0)
    return np.reshape(np.asarray(rgb, dtype=np.uint8), (h, w, 4))[:, :, :3]


def _pose_world(world: World, arrays, step: int) -> None:
    world.reset()
    hand = arrays.get("hand_measured", arrays.get("hand"))
    world.robot.reset(arrays["arm_joints"][step], np.zeros(5) if hand is None else hand[step])
    if "object_pose" in arrays:
        op = np.asarray(arrays["object_pose"][step]).reshape(-1, 7)
        for o, pose in zip(world.objects.values(), op):
            world.p.resetBasePositionAndOrientation(o.body, pose[:3].tolist(),
                                                    wxyz_to_xyzw(pose[3:]).tolist())


def _arrays(run) -> dict:
    if hasattr(run, "arrays"):                 # a Demonstration
        return run.arrays
    if hasattr(run, "arm_joints"):             # an ExecutionResult
        out = {"arm_joints": run.arm_joints, "hand_measured": run.hand}
        if "object_pose" in run.extra:
            out["object_pose"] = run.extra["object_pose"]
        return out
    return dict(run)


def render_png(scene: SceneConfig | dict, run, step: int = -1, path=None, world: World | None = None,
               **camera) -> np.ndarray:
    """Image of step ``step`` of ``run`` (a Demonstration, an ExecutionResult or a dict of
    arrays) in ``scene`` (or in ``world``, a built world of it); written to ``path`` (PNG) when
    given."""
    import imageio.v2 as imageio
    own = world is None
    world = World.build(scene) if own else world
    try:
        arrays = _arrays(run)
        _pose_world(world, arrays, step)
        img = render_world(world, **camera)
    finally:
        if own:
            world.close()
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        imageio.imwrite(path, img)
    return img


def render_gif(scene: SceneConfig | dict, run, path, every: int = 4, fps: int = 15, world: World | None = None,
               **camera) -> Path:
    """A GIF (or .mp4) of ``run``, one frame every ``every`` recorded steps."""
    import imageio.v2 as imageio
    own = world is None
    world = World.build(scene) if own else world
    try:
        arrays = _arrays(run)
        T = len(arrays["arm_joints"])
        frames = []
        for t in list(range(0, T, every)) + [T - 1]:
            _pose_world(world, arrays, t)
            frames.append(render_world(world, **camera))
    finally:
        if own:
            world.close()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".mp4":
        imageio.mimwrite(path, frames, fps=fps)
    else:
        imageio.mimwrite(path, frames, duration=1000 / fps, loop=0)   # imageio: milliseconds
    return path

