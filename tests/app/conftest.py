"""Fixtures of the application tests: configs composed from conf/ through Hydra's compose API."""
from __future__ import annotations

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

CONF = str(Path(__file__).resolve().parents[2] / "conf")

# a small experiment: 2 demos per interaction, 2 test demos, a coarse basis
TINY = ["data.demos_per_interaction=2", "scene.n_test=2", "model.num_basis=10",
        "model.num_steps=50", "model.n_init=2", "eval.loocv.max_components=2",
        "progress_bar=false"]


def compose_config(*overrides, config: str = "config"):
    """``conf/<config>.yaml`` composed with ``overrides``."""
    with initialize_config_dir(version_base="1.3", config_dir=CONF):
        return compose(config, overrides=list(overrides))


def tiny_config(tmp: Path, *extra, config: str = "config"):
    """The tiny hardness experiment, its data and run directory under ``tmp``."""
    return compose_config("+exp=hardness", f"data.root={tmp / 'data'}", f"run_dir={tmp / 'run'}",
                          *TINY, *extra, config=config)


@pytest.fixture
def make_cfg():
    """:func:`tiny_config`: make_cfg(tmp, *overrides, config="config")."""
    return tiny_config


@pytest.fixture
def compose_cfg():
    """:func:`compose_config`: compose_cfg(*overrides, config="config")."""
    return compose_config


@pytest.fixture(scope="session")
def trained(tmp_path_factory):
    """(tmp, cfg, results) of one tiny train() run (LOOCV-chosen components)."""
    from tacpromp_app.train import train
    tmp = tmp_path_factory.mktemp("pipeline")
    cfg = tiny_config(tmp, "model.n_components=auto")
    return tmp, cfg, train(cfg, log=lambda *a: None)
