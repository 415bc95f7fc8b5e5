"""train(cfg) and infer(cfg) end to end on a tiny configuration, through Hydra's compose API."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import train as train_mod  # noqa: E402
import infer as infer_mod  # noqa: E402
from tacpromp_torch.checkpoint import load_checkpoint, save_model  # noqa: E402

TINY = ["data.demos_per_interaction=2", "scene.n_test=2", "model.num_basis=10",
        "model.num_steps=50", "model.n_init=2", "eval.loocv.max_components=2",
        "trainer.progress_bar=false"]


def make_cfg(tmp: Path, *extra, config="config"):
    with initialize_config_dir(version_base="1.3", config_dir=str(ROOT / "conf")):
        return compose(config, overrides=["+exp=hardness", f"data.root={tmp / 'data'}",
                                          f"run_dir={tmp / 'run'}", *TINY, *extra])


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("pipeline")
    cfg = make_cfg(tmp, "model.n_components=auto")
    results = train_mod.train(cfg, log=lambda *a: None)
    return tmp, cfg, results


def test_train_writes_results_checkpoints_and_tensorboard(trained):
    tmp, cfg, results = trained
    run = tmp / "run"
    saved = json.loads((run / "results.json").read_text())
    for key in ("experiment", "n_components", "recognition_rate", "loocv", "table"):
        assert key in saved
    assert saved["experiment"] == "hardness"
    assert saved["loocv"]["n_components"] == [1, 2]
    assert len(saved["loocv"]["rmse_mean"]) == 2 == len(saved["loocv"]["rmse_std"])
    for name in ("promp", "tacpromp"):
        entry = saved["table"][name]
        assert entry["n_test"] == 2
        assert isinstance(entry["failures"], int)
        for m in ("arm_position_cm", "arm_orientation", "hand_rad", "tactile_N"):
            assert m in entry
    md = (run / "results.md").read_text()
    assert md.startswith("# Results: hardness")
    assert len(saved["per_demo"]) == 4
    for r in saved["per_demo"]:               # where a failure began, for every execution
        assert isinstance(r["object_moved"], dict) and isinstance(r["bridged"], list)
        assert len(r["ik_miss_max"]) == 2
        if r["failure"] or (r["interaction"] is not None and r["interaction"] != r["label"]):
            assert f"| {r['model']} | {r['demo']} | {r['label']} -> " in md
    events = list((run / "tensorboard").rglob("events.out.tfevents.*"))
    assert len(events) >= 2
    assert (run / "figures" / "loocv_rmse.png").is_file()


def test_tensorboard_holds_the_em_curve(trained):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    tmp, _, _ = trained
    acc = EventAccumulator(str(tmp / "run" / "tensorboard" / "tacpromp")).Reload()
    assert "em/log_likelihood" in acc.Tags()["scalars"]
    assert "loocv/rmse_mean" in acc.Tags()["scalars"]


def test_checkpoint_reload_gives_the_same_posterior(trained):
    tmp, cfg, _ = trained
    model, extra = load_checkpoint(tmp / "run" / "tacpromp.ckpt")
    assert extra["experiment"] == "hardness"
    s = torch.linspace(0, 500, 15, dtype=model.mean.dtype)
    twin = load_checkpoint(tmp / "run" / "tacpromp.ckpt")[0]
    a, b = model.condition({"tactile": s}), twin.condition({"tactile": s})
    assert torch.equal(a.mean, b.mean) and torch.equal(a.variance, b.variance)
    # and the checkpoint is the fitted model: re-saving and loading changes nothing
    save_model(tmp / "again.ckpt", model)
    c = load_checkpoint(tmp / "again.ckpt")[0].condition({"tactile": s})
    assert torch.equal(a.mean, c.mean)


def test_infer_writes_the_inferred_trajectory(trained):
    tmp, _, _ = trained
    cfg = make_cfg(tmp, f"checkpoint={tmp / 'run' / 'tacpromp.ckpt'}", "target.index=1",
                   "output=inf.npz", "execute=true", "render=true", config="infer")
    out = infer_mod.infer(cfg, log=lambda *a: None)
    assert "arm_position_cm" in out["errors"] or out["errors"]["failure"]
    for picture in out.get("pictures", []):
        assert Path(picture).stat().st_size > 1000
    with np.load(out["output"], allow_pickle=False) as z:
        assert z["mean"].shape == (50, 27) and z["variance"].shape == (50, 27)
        assert np.isfinite(z["mean"]).all()
        q = z["mean"][:, 23:27]
        np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-9)


def test_resume_reuses_the_fitted_models(trained):
    tmp, cfg, results = trained
    again = train_mod.train(make_cfg(tmp, "model.n_components=auto", "resume=true",
                                     "eval.execute=false", "eval.figures=false"),
                            log=lambda *a: None)
    assert again["n_components"] == results["n_components"]


def test_bad_configs_and_files_give_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="n_components"):
        train_mod.train(make_cfg(tmp_path, "model.n_components=zero"))
    with pytest.raises(ValueError, match="data.arm"):
        train_mod.train(make_cfg(tmp_path, "data.arm=elbow"))
    with pytest.raises(FileNotFoundError, match="no dataset"):
        train_mod.train(make_cfg(tmp_path, f"data.path={tmp_path / 'missing'}"))
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="corrupt"):
        load_checkpoint(bad)
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "nope.ckpt")


def test_dataset_whose_channels_do_not_match_the_layout(tmp_path):
    from tacpromp_torch import Demonstration, save_dataset
    demos = [Demonstration({"tactile": np.zeros((20, 12)), "hand": np.zeros((20, 5)),
                            "arm_pose": np.tile([0.5, 0, 0.5, 1, 0, 0, 0], (20, 1))}, 0, 0)]
    save_dataset(tmp_path / "ds", demos * 3)
    with pytest.raises(ValueError, match="tactile"):
        train_mod.train(make_cfg(tmp_path, f"data.path={tmp_path / 'ds'}"))


def test_unknown_experiment_names_the_available_ones(tmp_path):
    from hydra.errors import MissingConfigException
    with initialize_config_dir(version_base="1.3", config_dir=str(ROOT / "conf")):
        with pytest.raises(MissingConfigException, match="hardness"):
            compose("config", overrides=["+exp=hardnes"])


def test_corrupt_dataset_is_reported(tmp_path):
    from tacpromp_torch import Demonstration, load_dataset, save_dataset
    demos = [Demonstration({"tactile": np.zeros((5, 15))}, 0, 0)] * 2
    path = save_dataset(tmp_path / "ds", demos)
    (path / "meta.json").write_text("{not json")
    with pytest.raises(ValueError, match="corrupt"):
        load_dataset(path)
    path = save_dataset(tmp_path / "ds2", demos)
    (path / "demos" / "00001.npz").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="corrupt"):
        load_dataset(path)


def test_command_line_error_is_one_line(tmp_path):
    import subprocess
    proc = subprocess.run([sys.executable, str(ROOT / "train.py"),
                           f"data.path={tmp_path / 'nothing'}", f"hydra.run.dir={tmp_path / 'h'}"],
                          capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert proc.returncode == 2
    err = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(err) == 1 and "no dataset directory" in err[0]


def test_saving_a_dataset_never_leaves_half_a_dataset(tmp_path):
    from tacpromp_torch import Demonstration, load_dataset, save_dataset
    good = [Demonstration({"tactile": np.zeros((5, 15))}, 0, 0)] * 2
    path = save_dataset(tmp_path / "ds", good)
    bad = good + [Demonstration({"tactile": np.full((5, 15), np.nan)}, 0, 0)]
    with pytest.raises(ValueError, match="NaN"):
        save_dataset(path, bad)
    assert len(load_dataset(path)) == 2            # the old dataset is intact
    assert [p.name for p in tmp_path.iterdir()] == ["ds"]   # no temporary left behind
