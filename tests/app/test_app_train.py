"""train(cfg) end to end on a tiny configuration: results, checkpoints, TensorBoard, resume, and
the command line."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from tacpromp_app.train import train
from tacpromp_torch.checkpoint import load_checkpoint, save_model

ROOT = Path(__file__).resolve().parents[2]


def test_train_writes_results_checkpoints_and_tensorboard(trained):
    tmp, cfg, results, _ = trained
    run = tmp / "run"
    saved = json.loads((run / "results.json").read_text())
    for key in ("experiment", "n_components", "recognition_rate", "loocv", "table"):
        assert key in saved
    assert saved["experiment"] == "hardness"
    assert saved["loocv"]["n_components"] == [1, 2]
    assert len(saved["loocv"]["rmse_mean"]) == 2 == len(saved["loocv"]["rmse_std"])
    assert len(saved["loocv"]["grasp_mean"]) == 2 and saved["loocv"]["score"] == "grasp"
    assert all(g > 0 for g in saved["loocv"]["grasp_mean"])
    # the default rule: the smallest n whose grasp error is within 2 % of the best
    grasp = saved["loocv"]["grasp_mean"]
    assert saved["n_components"] == min(n for n, g in zip(saved["loocv"]["n_components"], grasp)
                                        if g <= 1.02 * min(grasp))
    for name in ("promp", "tacpromp"):
        entry = saved["table"][name]
        assert entry["n_test"] == 2
        assert isinstance(entry["failures"], int)
        for m in ("arm_position_cm", "arm_orientation", "hand_rad", "tactile_N"):
            assert m in entry
    md = (run / "results.md").read_text()
    assert md.startswith("# Results: hardness")
    grasp_row = next(line for line in md.splitlines() if line.startswith("| grasp |"))
    assert grasp_row.count("|") == 4              # n = 1, 2
    assert float(grasp_row.split("|")[2]) == pytest.approx(saved["loocv"]["grasp_mean"][0], abs=1e-4)
    # the paper's two rows and tacpromp_start (touch + start state), each over the 2 test demos
    assert list(saved["table"]) == ["tacpromp", "promp", "tacpromp_start"]
    assert len(saved["per_demo"]) == 6
    # eval.start_chooses=false: the touch alone chooses the component of tacpromp_start too
    chosen = {(r["model"], r["demo"]): r["component"] for r in saved["per_demo"]}
    assert all(chosen["tacpromp_start", d] == chosen["tacpromp", d] for d in range(2))
    for r in saved["per_demo"]:               # where a failure began, for every execution
        assert isinstance(r["object_moved"], dict) and isinstance(r["bridged"], list)
        assert len(r["ik_miss_max"]) == 2
        if r["failure"] or (r["interaction"] is not None and r["interaction"] != r["label"]):
            assert f"| {r['model']} | {r['demo']} | {r['label']} -> " in md
    events = list((run / "tensorboard").rglob("events.out.tfevents.*"))
    assert len(events) >= 2
    assert (run / "figures" / "loocv_rmse.png").is_file()


def test_results_carry_the_papers_numbers_from_conf_paper(trained):
    _, _, results, _ = trained
    assert results["paper"]["tacpromp"]["arm_position_cm"] == [2.97, 1.46]
    assert results["paper"]["promp"]["tactile_N"] == [1.622, 1.669]


def test_run_directory_holds_the_resolved_config(trained):
    tmp, _, _, _ = trained
    text = (tmp / "run" / "config.yaml").read_text()
    assert "experiment: hardness" in text and "${" not in text


def test_tensorboard_holds_the_em_curve_figures_and_hparams(trained):
    import yaml
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    tmp, _, results, _ = trained
    for name in ("tacpromp", "promp"):
        log_dir = tmp / "run" / "tensorboard" / name
        acc = EventAccumulator(str(log_dir)).Reload()
        assert "em/log_likelihood" in acc.Tags()["scalars"]
        model = load_checkpoint(tmp / "run" / f"{name}.ckpt")[0]
        curve = acc.Scalars("em/log_likelihood_chosen_start")   # a point per EM iteration
        assert [e.step for e in curve] == list(range(1, len(model.history_) + 1))
        assert [e.value for e in curve] == pytest.approx(model.history_, rel=1e-6)
        hparams = yaml.safe_load((log_dir / "hparams.yaml").read_text())
        assert hparams["experiment"] == "hardness" and hparams["model_name"] == name
        assert hparams["model"]["n_components"] == (results["n_components"]
                                                    if name == "tacpromp" else 1)
        assert "final/failures" in acc.Tags()["scalars"]   # the HParams tab's metrics
    acc = EventAccumulator(str(tmp / "run" / "tensorboard" / "tacpromp")).Reload()
    assert "loocv/rmse_mean" in acc.Tags()["scalars"]
    assert {"loocv_rmse", "conditioning", "em_log_likelihood"} <= set(acc.Tags()["images"])


def test_checkpoint_reload_gives_the_same_posterior(trained):
    tmp, cfg, _, _ = trained
    model, extra = load_checkpoint(tmp / "run" / "tacpromp.ckpt")
    assert extra["experiment"] == "hardness"
    s = torch.linspace(0, 500, 15, dtype=model.mean.dtype)
    twin = load_checkpoint(tmp / "run" / "tacpromp.ckpt")[0]
    a, b = model.condition({"tactile": s}), twin.condition({"tactile": s})
    assert torch.equal(a.mean, b.mean) and torch.equal(a.variance, b.variance)
    # and the checkpoint is the fitted model: re-saving and loading changes nothing
    save_model(model, tmp / "again.ckpt")
    c = load_checkpoint(tmp / "again.ckpt")[0].condition({"tactile": s})
    assert torch.equal(a.mean, c.mean)


def test_save_model_takes_torch_save_order_and_refuses_swapped_arguments(trained):
    tmp, _, _, _ = trained
    model = load_checkpoint(tmp / "run" / "tacpromp.ckpt")[0]
    with pytest.raises(TypeError, match="model first.*swapped"):
        save_model(tmp / "swapped.ckpt", model)
    assert not (tmp / "swapped.ckpt").exists()


def test_resume_reuses_the_fitted_models(trained, make_cfg):
    tmp, cfg, results, _ = trained
    again = train(make_cfg(tmp, "model.n_components=auto", "resume=true", "eval.execute=false",
                           "eval.figures=false"))
    assert again["n_components"] == results["n_components"]


def test_command_line_error_is_one_line(tmp_path):
    proc = subprocess.run([sys.executable, str(ROOT / "train.py"),
                           f"data.path={tmp_path / 'nothing'}", f"hydra.run.dir={tmp_path / 'h'}"],
                          capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert proc.returncode == 2
    err = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(err) == 1 and "no dataset directory" in err[0]


def test_the_console_is_short_and_the_chatter_is_in_the_log(trained):
    tmp, _, results, proc = trained
    run = tmp / "run"
    out = proc.stdout.splitlines()
    assert len(out) <= 30, proc.stdout
    assert out[0] == "TacProMPs experiment: hardness" and out[1] == f"run dir: {run}"
    for stage in ("data", "components", "fit", "evaluate", "figures"):
        assert any(line.startswith(stage + " ") and line.endswith(" s") for line in out), stage
    assert any(line.startswith("interaction recognition") and line.endswith("/2") for line in out)
    assert f"tensorboard: tensorboard --logdir {run / 'tensorboard'}" in out
    for name in ("results:", "figures:", "checkpoints:", "details:"):
        assert any(line.startswith(name) for line in out), name
    assert str(run / "tacpromp.ckpt") in proc.stdout and "loocv_rmse.png" in proc.stdout
    noise = ("argv[0]", "b3Warning", "GPU available", "Tip", "Warning", "_target_")
    assert not [n for n in noise if n in proc.stdout + proc.stderr]
    log = (run / "train.log").read_text()
    assert "GPU available" in log and "seed: 0" in log          # kept for whoever needs them
    assert "_target_" in (run / "config.yaml").read_text()


def test_verbose_brings_the_detail_back(tmp_path):
    """verbose=true prints what a quiet run keeps in the log: the config and per-demo lines."""
    from tacpromp_torch import Demonstration, save_dataset
    from tacpromp_torch.synthetic import multimodal_demos
    demos, labels, _ = multimodal_demos(4, 2, seed=0)
    save_dataset(tmp_path / "mine", [Demonstration({"tactile": d[:, :15].numpy(),
                                                    "hand": d[:, 15:20].numpy(),
                                                    "arm_pose": d[:, 20:].numpy()}, int(lab), 0)
                                     for d, lab in zip(demos, labels)])
    args = [sys.executable, str(ROOT / "train.py"), f"data.path={tmp_path / 'mine'}",
            f"data.test_path={tmp_path / 'mine'}", "model.n_components=2", "model.num_basis=8",
            "model.num_steps=30", "model.n_init=1", "eval.loocv.enabled=false",
            "eval.figures=false", f"hydra.run.dir={tmp_path / 'run'}"]
    quiet = subprocess.run(args, capture_output=True, text=True, cwd=tmp_path, timeout=300)
    loud = subprocess.run(args + ["verbose=true", f"hydra.run.dir={tmp_path / 'run2'}"],
                          capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert quiet.returncode == 0 == loud.returncode, quiet.stderr[-2000:] + loud.stderr[-2000:]
    assert "test demo 0" not in quiet.stdout and "_target_" not in quiet.stdout
    assert "test demo 0" in loud.stdout and "_target_" in loud.stdout
    assert "GPU available" in loud.stdout + loud.stderr


@pytest.mark.parametrize("folds, expected", [(5, 5), (50, 20)])
def test_the_loocv_folds_take_at_most_the_final_fits_restarts(compose_cfg, monkeypatch, folds,
                                                              expected):
    """The folds are fit with eval.loocv.n_init restarts (never more than model.n_init, the
    final fit's), and the grasp rule picks the smallest n within 2 % of the best."""
    import tacpromp_app.train as train_module
    from tacpromp_app.config import model_kwargs, validate

    cfg = validate(compose_cfg("+exp=hardness", "model.n_init=20", f"eval.loocv.n_init={folds}",
                               "eval.loocv.max_components=3"))
    seen = {}

    class Curve:
        def summary(self, score):
            assert score == "grasp"
            return {1: (1.0, 0.0), 2: (0.505, 0.0), 3: (0.5, 0.0)}

    def fake_loocv(demos, candidates, **kw):
        seen.update(kw, candidates=list(candidates))
        return Curve()

    monkeypatch.setattr(train_module, "loocv", fake_loocv)
    n, rule, _ = train_module.select_components(cfg, [None] * 10)
    assert seen["n_init"] == expected and seen["candidates"] == [1, 2, 3]
    assert n == 2 and "grasp error" in rule
    assert model_kwargs(cfg)["n_init"] == 20
