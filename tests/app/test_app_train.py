"""train(cfg) end to end on a tiny configuration: results, checkpoints, TensorBoard, resume, and
the command line."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import torch

from tacpromp_app.train import train
from tacpromp_torch.checkpoint import load_checkpoint, save_model

ROOT = Path(__file__).resolve().parents[2]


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


def test_results_carry_the_papers_numbers_from_conf_paper(trained):
    _, _, results = trained
    assert results["paper"]["tacpromp"]["arm_position_cm"] == [2.97, 1.46]
    assert results["paper"]["promp"]["tactile_N"] == [1.622, 1.669]


def test_run_directory_holds_the_resolved_config(trained):
    tmp, _, _ = trained
    text = (tmp / "run" / "config.yaml").read_text()
    assert "experiment: hardness" in text and "${" not in text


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


def test_resume_reuses_the_fitted_models(trained, make_cfg):
    tmp, cfg, results = trained
    again = train(make_cfg(tmp, "model.n_components=auto", "resume=true", "eval.execute=false",
                           "eval.figures=false"), log=lambda *a: None)
    assert again["n_components"] == results["n_components"]


def test_command_line_error_is_one_line(tmp_path):
    proc = subprocess.run([sys.executable, str(ROOT / "train.py"),
                           f"data.path={tmp_path / 'nothing'}", f"hydra.run.dir={tmp_path / 'h'}"],
                          capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert proc.returncode == 2
    err = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(err) == 1 and "no dataset directory" in err[0]
