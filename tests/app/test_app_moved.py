"""The moved-object experiments: context rows from the demos' recorded placement, start rows,
infer.py's object pose; on synthetic data (fast) and on a tiny simulated run (slow)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from tacpromp_app.config import ConfigError
from tacpromp_app.infer import infer
from tacpromp_app.train import train
from tacpromp_torch import Demonstration, save_dataset
from tacpromp_torch.synthetic import multimodal_demos

SMALL = ["model.num_basis=8", "model.num_steps=30", "model.n_init=1", "eval.loocv.enabled=false",
         "model.n_components=3", "progress_bar=false", "eval.figures=false", "~logger"]
ROWS = ("tacpromp", "promp", "tacpromp_start", "tacpromp_context", "tacpromp_context_start")


def moved_dataset(path, seed: int, per_mode: int) -> str:
    """Synthetic demos whose whole arm path is shifted with an 'object' placed up to 5 cm off
    in x and y; the placement, measured with 1 mm noise, recorded as ``context_obj`` (T, 3)."""
    demos, labels, _ = multimodal_demos(per_mode, 3, seed=seed)
    rng = np.random.default_rng(seed)
    out = []
    for d, label in zip(demos, labels):
        d = d.numpy().copy()
        shift = rng.uniform(-0.05, 0.05, size=2)
        d[:, 20:22] += shift
        pose = np.array([0.5 + shift[0], shift[1], 0.0])
        seen = pose + rng.normal(size=3) * [0.001, 0.001, math.radians(0.5)]
        T = len(d)
        out.append(Demonstration({"tactile": d[:, :15], "hand": d[:, 15:20], "arm_pose": d[:, 20:],
                                  "context_obj": np.tile(seen, (T, 1)),
                                  "placement_obj": np.tile(pose, (T, 1))}, label=int(label)))
    save_dataset(path, out)
    return str(path)


@pytest.fixture(scope="module")
def moved_run(tmp_path_factory):
    from tests.app.conftest import compose_config
    tmp = tmp_path_factory.mktemp("moved")
    train_dir = moved_dataset(tmp / "train", 0, 20)
    test_dir = moved_dataset(tmp / "test", 9, 3)
    over = [f"data.path={train_dir}", f"data.test_path={test_dir}", f"run_dir={tmp / 'run'}",
            f"data.root={tmp / 'none'}", "model.context={obj: 3}", *SMALL]
    cfg = compose_config(*over)
    return tmp, cfg, train(cfg), over


def test_context_and_start_rows_are_reported_over_the_same_test_demos(moved_run):
    tmp, cfg, results, _ = moved_run
    table = results["table"]
    assert tuple(table) == ROWS
    for name in ROWS:
        entry = table[name]
        assert entry["n_test"] == 9 and entry["failures"] == 0
        for m in ("arm_position_cm", "arm_orientation", "hand_rad", "arm_position_cm_traj",
                  "hand_rad_traj"):           # (predictions scored: no touch read back)
            assert all(math.isfinite(v) for v in entry[m]), (name, m)
            assert all(math.isfinite(v) for v in entry["all"][m]), (name, m)
        demos = [r["demo"] for r in results["per_demo"] if r["model"] == name]
        assert demos == list(range(9))
    # the arm path moves with the object (shifts of 2.9 cm sd per axis): knowing where it is
    # must help (what is left is the grasp point the touch tells within a mode)
    assert table["tacpromp_context"]["arm_position_cm"][0] < \
        0.75 * table["tacpromp"]["arm_position_cm"][0]
    # the start state anchors the start of the path
    assert table["tacpromp_context_start"]["arm_position_cm_traj"][0] < \
        table["tacpromp_context"]["arm_position_cm_traj"][0]
    md = (tmp / "run" / "results.md").read_text()
    assert "TacProMPs+obj+start (this run)" in md
    assert (tmp / "run" / "tacpromp_context.ckpt").is_file()


def test_infer_takes_an_object_pose_and_a_start_state(moved_run, compose_cfg):
    """Moving the given object pose by 3 cm in x moves the inferred grasp by about that."""
    tmp, cfg, _, over = moved_run
    ckpt = tmp / "run" / "tacpromp_context.ckpt"
    finals = []
    for dx in (0.0, 0.03):
        c = compose_cfg(*over, f"checkpoint={ckpt}", f"run_dir={tmp / f'infer{dx}'}",
                        f"target.object_pose=[{0.5 + dx},0.0,0.0]", "target.start=demo",
                        config="infer")
        out = infer(c)
        assert out["object_pose"].tolist() == [0.5 + dx, 0.0, 0.0]
        finals.append(out["mean"][-1, 20:23])
    step = finals[1] - finals[0]
    assert abs(step[0] - 0.03) < 0.006 and abs(step[1]) < 0.006
    with pytest.raises(ConfigError, match="target.object_pose.obj: expected 3 finite numbers"):
        infer(compose_cfg(*over, f"checkpoint={ckpt}", "target.object_pose=[0.5,0.0]",
                          config="infer"))
    with pytest.raises(ConfigError, match="target.start must be 'demo' or 'none'"):
        infer(compose_cfg(*over, f"checkpoint={ckpt}", "target.start=yes", config="infer"))
    plain = tmp / "run" / "tacpromp.ckpt"
    with pytest.raises(ConfigError, match="has no context"):
        infer(compose_cfg(*over, f"checkpoint={plain}", "target.object_pose=[0.5,0.0,0.0]",
                          config="infer"))


@pytest.mark.slow
def test_a_tiny_simulated_moved_experiment(tmp_path, compose_cfg):
    """+exp=hardness_moved end to end on tiny sizes: every row executed, finite measures."""
    tmp = tmp_path
    cfg = compose_cfg("+exp=hardness_moved", f"data.root={tmp / 'data'}", f"run_dir={tmp / 'run'}",
                      "data.demos_per_interaction=2", "scene.n_test=2", "model.num_basis=10",
                      "model.num_steps=50", "model.n_init=2", "eval.loocv.enabled=false",
                      "model.n_components=2", "progress_bar=false", "eval.figures=false")
    results = train(cfg)
    assert tuple(results["table"]) == ROWS
    for name in ROWS:
        entry = results["table"][name]
        assert entry["n_test"] == 2
        for m in ("arm_position_cm", "tactile_N", "arm_position_cm_traj"):
            assert all(math.isfinite(v) for v in entry["all"][m]), (name, m)
    # eval.start_model=blend (the default): +obj+start is +object's posterior executed from the
    # same start state (both rows of a moved scene start there): the same job, the same run
    # (executed once, execute_all copying it; PyBullet is deterministic per job either way)
    by = {(r["model"], r["demo"]): r for r in results["per_demo"]}
    for d in range(2):
        a, b = by["tacpromp_context_start", d], by["tacpromp_context", d]
        for m in ("arm_position_cm_traj", "hand_rad_traj", "tactile_N", "failure"):
            assert a[m] == b[m], (d, m)
    # infer.py executes the framed context model (start_object) from the demo's start state
    # and scores it as the evaluation scored that row
    out = infer(compose_cfg("+exp=hardness_moved", f"data.root={tmp / 'data'}",
                            f"checkpoint={tmp / 'run' / 'tacpromp_context.ckpt'}",
                            f"run_dir={tmp / 'infer'}", "data.demos_per_interaction=2",
                            "scene.n_test=2", "target.index=1", "target.start=demo",
                            "execute=true", "progress_bar=false", config="infer"))
    row = next(r for r in results["per_demo"]
               if r["model"] == "tacpromp_context_start" and r["demo"] == 1)
    assert out["errors"]["failure"] == row["failure"]
    assert out["errors"]["arm_position_cm"] == pytest.approx(row["arm_position_cm"], rel=1e-9)


def test_infer_with_the_start_state_on_a_framed_model(moved_run, compose_cfg):
    """A model in the start-object frame (the hardness_moved default) takes the demo's start
    state in infer.py: the inferred motion starts where the test demo started."""
    from tacpromp_torch import load_dataset
    tmp, _, _, over = moved_run
    framed = [*over, f"run_dir={tmp / 'framed'}", "model.arm_frame=start_object",
              "model.frame_context=obj", "eval.rows=[tacpromp_context]"]
    train(compose_cfg(*framed))
    ckpt = tmp / "framed" / "tacpromp_context.ckpt"
    test_path = next(o.split("=", 1)[1] for o in over if o.startswith("data.test_path="))
    first = load_dataset(test_path).demos[2].arrays["arm_pose"][0, :3]
    miss = {}
    for start in ("demo", "none"):
        out = infer(compose_cfg(*framed, f"checkpoint={ckpt}", f"run_dir={tmp / start}",
                                "target.index=2", f"target.start={start}", config="infer"))
        miss[start] = float(np.linalg.norm(out["mean"][0, 20:23] - first))
    # the arm's measurement noise is 1e-4 (1 cm sd): the start is pinned to well within it
    assert miss["demo"] < 5e-3 and miss["demo"] < 0.2 * miss["none"], miss
