import sys
from contextlib import contextmanager
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))


@contextmanager
def scene_world(path: str):
    """The PyBullet world of the scene config at ``path`` (1 torch thread), closed after."""
    import torch
    from omegaconf import OmegaConf

    from sim.scenes import World
    torch.set_num_threads(1)
    world = World.build(OmegaConf.load(path))
    try:
        yield world
    finally:
        world.close()


def first_demo(world, label: int, seed: int = 0, tries: int = 10):
    """The first successful scripted demo of interaction ``label`` from ``seed`` on."""
    from sim.demonstrator import demonstrate
    for s in range(seed, seed + tries):
        demo, failure, _ = demonstrate(world, label, s, "zero")
        if demo is not None:
            return demo
    raise AssertionError(f"no successful demo of interaction {label}: {failure}")
