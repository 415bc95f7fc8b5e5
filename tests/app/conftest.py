"""Fixtures of the application tests: configs composed from conf/ through Hydra's compose API,
and one tiny run of the main job through its command line."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

ROOT = Path(__file__).resolve().parents[2]
CONF = str(ROOT / "conf")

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
    """(tmp, cfg, results, process) of the README's main job, ``python train.py +exp=hardness``,
    on the tiny configuration (LOOCV-chosen components), run as a command."""
    tmp = tmp_path_factory.mktemp("pipeline")
    overrides = ["+exp=hardness", f"data.root={tmp / 'data'}", f"run_dir={tmp / 'run'}", *TINY,
                 "model.n_components=auto", f"hydra.run.dir={tmp / 'run'}"]
    proc = subprocess.run([sys.executable, str(ROOT / "train.py"), *overrides],
                          capture_output=True, text=True, cwd=tmp, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    cfg = tiny_config(tmp, "model.n_components=auto")
    return tmp, cfg, json.loads((tmp / "run" / "results.json").read_text()), proc
