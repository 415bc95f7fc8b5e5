"""A user's own demonstrations: the README's commands (scripts/synthetic_dataset.py, train.py
with data.path, the multirun sweep) run end to end without the simulation, results named
after the dataset, no paper columns; executing without a simulated scene is refused first."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from tacpromp_app.config import ConfigError, validate
from tacpromp_app.train import train
from tacpromp_torch import Demonstration, save_dataset

ROOT = Path(__file__).resolve().parents[2]
SMALL = ["model.num_basis=8", "model.num_steps=30", "model.n_init=1",
         "eval.loocv.max_components=3", "progress_bar=false"]


def synthetic(path: Path, *args: str) -> Path:
    """The README's ``python scripts/synthetic_dataset.py PATH [args]``."""
    subprocess.run([sys.executable, str(ROOT / "scripts" / "synthetic_dataset.py"), str(path),
                    *args], check=True, capture_output=True, timeout=120)
    return path


@pytest.fixture(scope="module")
def own_data(tmp_path_factory):
    """(train, test) dataset directories of synthetic demonstrations, as in the README."""
    tmp = tmp_path_factory.mktemp("own")
    return (synthetic(tmp / "synthetic", "--per-mode", "6"),
            synthetic(tmp / "synthetic_test", "--per-mode", "2", "--seed", "9"))


@pytest.fixture
def no_simulation(monkeypatch):
    """Recording or executing anything in PyBullet fails the test."""
    import sim.executor
    import sim.record

    def refuse(*args, **kwargs):
        raise AssertionError("the simulation ran")
    monkeypatch.setattr(sim.record, "generate", refuse)
    monkeypatch.setattr(sim.executor, "execute", refuse)


def test_own_data_alone_is_scored_by_loocv_only(own_data, tmp_path, compose_cfg, no_simulation):
    cfg = compose_cfg(f"data.path={own_data[0]}", f"data.root={tmp_path / 'empty'}",
                      f"run_dir={tmp_path / 'run'}", *SMALL)
    results = train(cfg)
    assert results["experiment"] == "synthetic" and results["paper"] is None
    assert results["table"] is None and results["test_dataset"] is None
    assert "LOOCV only" in results["scored"] and results["loocv"]["n_components"] == [1, 2, 3]
    assert not (tmp_path / "empty").exists()                  # nothing simulated, nothing cached
    md = (tmp_path / "run" / "results.md").read_text()
    assert md.startswith("# Results: synthetic") and "paper" not in md
    assert "data.test_path" in md


def test_own_test_data_scores_the_predictions(own_data, tmp_path, compose_cfg, no_simulation):
    cfg = compose_cfg(f"data.path={own_data[0]}", f"data.test_path={own_data[1]}",
                      f"run_dir={tmp_path / 'run'}", "model.n_components=3", *SMALL)
    results = train(cfg)
    assert results["experiment"] == "synthetic" and results["paper"] is None
    assert results["scored"] == "predicted"
    assert results["table"]["tacpromp"]["n_test"] == 6
    assert results["table"]["tacpromp"]["arm_position_cm"] is not None
    md = (tmp_path / "run" / "results.md").read_text()
    assert "(paper)" not in md and "| ProMPs (this run) | TacProMPs (this run) |" in md


def test_executing_own_data_is_refused_before_any_work(own_data, tmp_path, compose_cfg):
    for extra in ([], [f"data.test_path={own_data[1]}"]):
        cfg = compose_cfg(f"data.path={own_data[0]}", "eval.execute=true",
                          f"run_dir={tmp_path / 'run'}", *extra, *SMALL)
        with pytest.raises(ConfigError, match="eval.execute=false"):
            train(cfg)
        assert not (tmp_path / "run").exists()


def test_a_test_set_recorded_in_the_scene_is_executed(tmp_path, compose_cfg):
    """eval.execute unset: executed where the test demos were recorded in the scene."""
    cfg = compose_cfg("+exp=hardness")
    demo = Demonstration({"tactile": [[0.0] * 15] * 3}, 0, 0)
    save_dataset(tmp_path / "rec", [demo], {"scene_config": OmegaConf.to_container(cfg.scene)})
    save_dataset(tmp_path / "other", [demo])
    assert validate(cfg).eval.execute is True
    assert validate(compose_cfg("+exp=hardness", f"data.test_path={tmp_path / 'rec'}")
                    ).eval.execute is True
    assert validate(compose_cfg("+exp=hardness", f"data.test_path={tmp_path / 'other'}")
                    ).eval.execute is False
    assert validate(compose_cfg("+exp=hardness", f"data.path={tmp_path / 'other'}")
                    ).paper is None


def test_the_readme_commands_run_without_pybullet(own_data, tmp_path):
    """``python train.py data.path=... eval.execute=false`` and the multirun sweep of the README,
    with a pybullet that cannot be imported."""
    fake = tmp_path / "fake"
    fake.mkdir()
    (fake / "pybullet.py").write_text("raise ImportError('pybullet was imported')\n")
    env = {"PYTHONPATH": str(fake), "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}
    train_py = str(ROOT / "train.py")
    single = subprocess.run([sys.executable, train_py, f"data.path={own_data[0]}",
                             "eval.execute=false", f"hydra.run.dir={tmp_path / 'single'}", *SMALL],
                            capture_output=True, text=True, cwd=tmp_path, env=env, timeout=300)
    assert single.returncode == 0, single.stderr[-3000:]
    assert "LOOCV only" in single.stdout and len(single.stdout.splitlines()) <= 30
    assert json.loads((tmp_path / "single" / "results.json").read_text())["experiment"] \
        == "synthetic"
    try:
        import hydra_plugins.hydra_joblib_launcher  # noqa: F401
        launcher = ["hydra/launcher=joblib", "hydra.launcher.n_jobs=2"]
    except ImportError:                              # the [sweep] extra is not installed
        launcher = []
    sweep = subprocess.run([sys.executable, train_py, "-m", *launcher, f"data.path={own_data[0]}",
                            f"data.test_path={own_data[1]}", "eval.execute=false",
                            "model.n_components=3,6", "model.covariance=shrunk,full",
                            f"hydra.sweep.dir={tmp_path / 'sweep'}", *SMALL],
                           capture_output=True, text=True, cwd=tmp_path, env=env, timeout=600)
    assert sweep.returncode == 0, sweep.stderr[-3000:]
    runs = sorted((tmp_path / "sweep").glob("*/results.json"))
    assert len(runs) == 4
    for path in runs:
        r = json.loads(path.read_text())
        assert r["experiment"] == "synthetic" and r["scored"] == "predicted" and r["paper"] is None
