"""infer(cfg): the motion for a desired tactile response, from a train() checkpoint."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from tacpromp_app.infer import infer


def test_infer_writes_the_inferred_trajectory_next_to_its_checkpoint(trained, make_cfg, capsys):
    tmp, _, _, _ = trained
    ckpt = tmp / "run" / "tacpromp.ckpt"
    cfg = make_cfg(tmp, f"checkpoint={ckpt}", "target.index=1", "output=inf.npz",
                   "execute=true", "render=true", "run_dir=null", config="infer")
    out = infer(cfg)
    assert Path(out["output"]) == tmp / "run" / "infer-tacpromp-1" / "inf.npz"
    assert "arm_position_cm" in out["errors"] or out["errors"]["failure"]
    printed = capsys.readouterr().out
    assert "measure" in printed and "unit" in printed and out["output"] in printed
    if "tactile_N" in out["errors"]:
        assert any(line.startswith("ATRE") and line.rstrip().endswith(" N")
                   for line in printed.splitlines())
    assert "argv[0]" not in printed
    for picture in out.get("pictures", []):
        assert Path(picture).stat().st_size > 1000
        assert picture in printed
    with np.load(out["output"], allow_pickle=False) as z:
        assert z["mean"].shape == (50, 27) and z["variance"].shape == (50, 27)
        assert np.isfinite(z["mean"]).all()
        q = z["mean"][:, 23:27]
        np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-9)


def test_the_gif_plays_at_its_frame_rate(trained, make_cfg):
    """sim.render.render_gif writes 15 frames per second: ~67 ms per frame (GIF: 60-70 ms)."""
    tmp, _, _, _ = trained
    cfg = make_cfg(tmp, f"checkpoint={tmp / 'run' / 'tacpromp.ckpt'}", "target.index=0",
                   "render=true", f"run_dir={tmp / 'gif'}", config="infer")
    gifs = [p for p in infer(cfg).get("pictures", []) if p.endswith(".gif")]
    assert gifs, "nothing was executed, so nothing was rendered"
    with Image.open(gifs[0]) as gif:
        assert gif.n_frames > 1
        delays = []
        for i in range(gif.n_frames):
            gif.seek(i)
            delays.append(gif.info.get("duration", 0))
    assert all(50 <= d <= 80 for d in delays), delays


def test_infer_with_the_touch_closure_aims_at_the_posteriors_final_touch(trained, make_cfg,
                                                                         monkeypatch):
    """eval.controller=touch: infer executes with the final closure driven towards the
    anticipated touch, the posterior mean's final 15 tactile values (what it wrote)."""
    tmp, _, _, _ = trained
    seen = _spy_execute(monkeypatch)
    cfg = make_cfg(tmp, f"checkpoint={tmp / 'run' / 'tacpromp.ckpt'}", "target.index=0",
                   "output=touch.npz", "execute=true", "eval.controller=touch",
                   f"run_dir={tmp / 'touch'}", config="infer")
    out = infer(cfg)
    assert seen["controller"] == "touch"
    with np.load(out["output"], allow_pickle=False) as z:
        np.testing.assert_array_equal(np.asarray(seen["touch_target"]), z["mean"][-1, :15])
    assert "arm_position_cm" in out["errors"] or out["errors"]["failure"]


def _spy_execute(monkeypatch) -> dict:
    """sim.executor.execute, run as it is, recording the keyword arguments of its last call."""
    import sim.executor
    seen = {}
    real = sim.executor.execute

    def spy(*args, **kwargs):
        seen.update(kwargs)
        return real(*args, **kwargs)

    monkeypatch.setattr(sim.executor, "execute", spy)
    return seen


def _medoid(q: np.ndarray) -> np.ndarray:
    """Brute force: the posture with the least summed max-joint distance to the others."""
    costs = [sum(np.abs(a - b).max() for b in q) for a in q]
    return q[int(np.argmin(costs))]


def test_infer_executes_towards_the_checkpoints_grasp_posture(trained, make_cfg, monkeypatch):
    """eval.posture_prior (the default): the checkpoint carries the grasp postures, and infer's
    execution ends near the chosen component's, as the evaluation's does: the medoid of the
    final arm joints of the training demos of the interaction that component maps to (the map
    of results.json, written by the evaluation); ProMPs: of all training demos."""
    from tacpromp_torch.data import load_dataset
    tmp, _, results, _ = trained
    train = load_dataset(results["train_dataset"])
    finals = np.stack([np.asarray(d.arrays["arm_joints"][-1], dtype=float) for d in train.demos])
    labels = np.array([int(d.label) for d in train.demos])
    for name in ("tacpromp", "promp"):
        seen = _spy_execute(monkeypatch)
        cfg = make_cfg(tmp, f"checkpoint={tmp / 'run' / f'{name}.ckpt'}", "target.index=0",
                       "execute=true", f"run_dir={tmp / f'posture-{name}'}", config="infer")
        out = infer(cfg)
        if name == "promp":
            want = _medoid(finals)
        else:
            interaction = results["component_interactions"][str(out["component"])]
            want = _medoid(finals[labels == interaction])
        np.testing.assert_array_equal(np.asarray(seen["posture"]), want)
        log = (tmp / f"posture-{name}" / "infer.log").read_text()
        assert "not applied here" not in log and "grasp posture: the IK ends near" in log


def test_infer_with_guard_grasp_passes_the_interactions_posture_branches(trained, make_cfg,
                                                                        monkeypatch):
    """eval.guard_grasp: infer's execution gets the chosen component's posture and the other
    IK branches' postures of its interaction (``posture_branches`` of the training demos'
    final joints; the first row the medoid, as without); a checkpoint without the branches
    (written before them) passes the posture alone."""
    from tacpromp_app.evaluation import posture_branches
    from tacpromp_torch.checkpoint import load_checkpoint, save_model
    from tacpromp_torch.data import load_dataset
    tmp, _, results, _ = trained
    train = load_dataset(results["train_dataset"])
    finals = np.stack([np.asarray(d.arrays["arm_joints"][-1], dtype=float) for d in train.demos])
    labels = np.array([int(d.label) for d in train.demos])
    seen = _spy_execute(monkeypatch)
    cfg = make_cfg(tmp, f"checkpoint={tmp / 'run' / 'tacpromp.ckpt'}", "target.index=0",
                   "execute=true", "eval.guard_grasp=true", "eval.transit_guard=true",
                   f"run_dir={tmp / 'branches'}",
                   config="infer")
    out = infer(cfg)
    interaction = results["component_interactions"][str(out["component"])]
    want = posture_branches(finals[labels == interaction])
    np.testing.assert_array_equal(np.asarray(seen["posture"]), want)
    np.testing.assert_array_equal(want[0], _medoid(finals[labels == interaction]))
    model, extra = load_checkpoint(tmp / "run" / "tacpromp.ckpt")
    older = dict(extra, grasp_postures={k: v for k, v in extra["grasp_postures"].items()
                                        if k != "branches"})
    save_model(model, tmp / "older.ckpt", older)
    seen.clear()
    cfg = make_cfg(tmp, f"checkpoint={tmp / 'older.ckpt'}", "target.index=0", "execute=true",
                   "eval.guard_grasp=true", "eval.transit_guard=true",
                   f"run_dir={tmp / 'branches-old'}", config="infer")
    infer(cfg)
    np.testing.assert_array_equal(np.asarray(seen["posture"]), want[:1])


def test_a_checkpoint_without_postures_executes_without_them_and_says_so(trained, make_cfg,
                                                                        monkeypatch, capsys):
    """A checkpoint written before the postures were saved (or from demos without recorded
    joints) executes as with eval.posture_prior=false and says so; a malformed entry is an
    error that names it, before anything is executed."""
    import pytest
    from tacpromp_app.config import ConfigError
    from tacpromp_torch.checkpoint import load_checkpoint, save_model
    tmp, _, _, _ = trained
    model, extra = load_checkpoint(tmp / "run" / "tacpromp.ckpt")
    old = dict(extra)
    old.pop("grasp_postures")
    save_model(model, tmp / "old.ckpt", old)
    seen = _spy_execute(monkeypatch)
    cfg = make_cfg(tmp, f"checkpoint={tmp / 'old.ckpt'}", "target.index=0", "execute=true",
                   f"run_dir={tmp / 'posture-old'}", config="infer")
    infer(cfg)
    assert seen["posture"] is None
    assert "posture_prior is not applied here" in capsys.readouterr().out
    bad = dict(extra, grasp_postures={"all": [0.0] * 6, "by_component": {}})
    save_model(model, tmp / "bad.ckpt", bad)
    seen.clear()
    cfg = make_cfg(tmp, f"checkpoint={tmp / 'bad.ckpt'}", "target.index=0", "execute=true",
                   f"run_dir={tmp / 'posture-bad'}", config="infer")
    with pytest.raises(ConfigError, match="grasp posture"):
        infer(cfg)
    assert not seen


def test_the_console_says_what_the_transit_guard_did():
    """``guard_text``: each of the guard's outcomes (``sim.executor.execute``'s
    ``extra["guard"]``) in words: clear, lifted, bridged, both, nothing cleared, late bridges
    passed over, the arm cleared by a turn or another posture."""
    from tacpromp_app.infer import guard_text
    base = {"transit_end": 60, "hits": [], "n_hits": 0, "lift_m": 0.0, "cleared": True}
    assert guard_text(base) == "transit guard: the commanded transit keeps clear"
    hit = {**base, "hits": [12, 14], "n_hits": 2}
    lifted = guard_text({**hit, "lift_m": 0.08})
    assert "2 checked steps" in lifted and "lifted by 8 cm to clear it" in lifted
    assert "bridged" not in lifted
    bridged = guard_text({**hit, "connect": 0.3})
    assert "bridged onto the motion's IK track at 30% of it to clear it" in bridged
    assert "lifted" not in bridged
    both = guard_text({**hit, "connect": 0.2, "lift_m": 0.12})
    assert "at 20% of it and the transit lifted by 12 cm to clear it" in both
    failed = guard_text({**hit, "cleared": False})
    assert "nothing tried cleared it: executed as inferred" in failed
    # eval.guard_grasp: the arm in an object at the approach or grasp, turned or not
    clear_arm = {**base, "n_arm_hits": 0, "arm_hits": [], "turn_deg": 0.0, "arm_cleared": True}
    assert guard_text(clear_arm) == guard_text(base)
    turned = guard_text({**clear_arm, "n_arm_hits": 5, "turn_deg": -8.0, "pivot": "bottle"})
    assert turned.startswith("transit guard: the commanded transit keeps clear; ")
    assert "(5 checked steps): the motion turned by -8 deg about the bottle's axis" in turned
    stuck = guard_text({**hit, "n_arm_hits": 3, "arm_cleared": False, "pivot": "mug"})
    assert "lifted" not in stuck and stuck.endswith("no other posture or turn cleared it: "
                                                    "executed as inferred")
    other = guard_text({**clear_arm, "n_arm_hits": 4, "posture": 2, "pivot": "bar"})
    assert other.endswith("(4 checked steps): the IK ended near another demonstrated grasp "
                          "posture (branch 2) to clear it") and "turned" not in other
    # eval.guard_late_bridges: bridges passed over before the one kept (or the lift)
    late = guard_text({**hit, "connect": 0.3, "late_rejected": 1, "lift_m": 0.08})
    assert "at 30% of it and 1 bridge(s) joining after the transit's end passed over" in late
    assert "lifted by 8 cm to clear it" in late
