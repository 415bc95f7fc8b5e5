"""Fixtures of the world's tests: scene configs composed from conf/scene, worlds, demos."""
from contextlib import contextmanager
from pathlib import Path

import pytest

CONF = Path(__file__).resolve().parents[2] / "conf"


def _compose_scene(name: str) -> dict:
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        cfg = compose(overrides=[f"+scene={name}"])
    return OmegaConf.to_container(cfg.scene, resolve=True)


@pytest.fixture(scope="session")
def scene_dict():
    """``scene_dict(name)``: the plain dict of conf/scene/<name>.yaml, composed by Hydra (its
    shared base included), as an application passes it to the world."""
    cache = {}

    def get(name: str) -> dict:
        if name not in cache:
            cache[name] = _compose_scene(name)
        return cache[name]
    return get


@pytest.fixture(scope="session")
def scene_config(scene_dict):
    """``scene_config(name)``: the :class:`sim.config.SceneConfig` of conf/scene/<name>.yaml."""
    from sim.config import SceneConfig
    return lambda name: SceneConfig.from_dict(scene_dict(name))


@pytest.fixture(scope="session")
def scene_world(scene_config):
    """``with scene_world(name) as world``: the PyBullet world of a scene (1 torch thread),
    closed after."""
    @contextmanager
    def build(name: str):
        import torch

        from sim.scenes import World
        torch.set_num_threads(1)
        world = World.build(scene_config(name))
        try:
            yield world
        finally:
            world.close()
    return build


@pytest.fixture(scope="session")
def first_demo():
    """``first_demo(world, label, seed=0, tries=10)``: the first successful scripted demo of
    interaction ``label`` from ``seed`` on (zero sensor noise)."""
    def get(world, label: int, seed: int = 0, tries: int = 10):
        from sim.demonstrator import demonstrate
        failure = None
        for s in range(seed, seed + tries):
            demo, failure, _ = demonstrate(world, label, s, "zero")
            if demo is not None:
                return demo
        raise AssertionError(f"no successful demo of interaction {label}: {failure}")
    return get
