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


def synthetic_evaluation():
    """Synthetic demos, a 3-demo test dataset of them and the two models the evaluation scores
    (tacpromp, promp; 8 basis functions, 30 steps): (demos, labels, test, test_demos, models),
    for evaluations whose executor a test replaces."""
    from tacpromp_app.datasets import sources
    from tacpromp_torch import Demonstration, TacProMPMixture
    from tacpromp_torch.data import DemoDataset
    from tacpromp_torch.synthetic import multimodal_demos
    demos, labels, _ = multimodal_demos(4, 3, seed=0)
    test = DemoDataset([Demonstration({"tactile": d[:, :15].numpy(), "hand": d[:, 15:20].numpy(),
                                       "arm_pose": d[:, 20:].numpy()}, int(lab), 0)
                        for d, lab in zip(demos[::4], labels[::4])], {})
    test_demos = test.trajectories({"tactile": 15, "hand": 5, "arm": 7}, sources("pose"))
    kw = dict(layout={"tactile": 15, "hand": 5, "arm": 7}, num_basis=8, num_steps=30, n_init=1)
    models = {"tacpromp": TacProMPMixture(3, **kw).fit(demos),
              "promp": TacProMPMixture(1, **kw).fit(demos)}
    return demos, labels, test, test_demos, models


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
