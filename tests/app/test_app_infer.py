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
    import sim.executor
    tmp, _, _, _ = trained
    seen = {}
    real = sim.executor.execute

    def spy(*args, **kwargs):
        seen.update(kwargs)
        return real(*args, **kwargs)

    monkeypatch.setattr(sim.executor, "execute", spy)
    cfg = make_cfg(tmp, f"checkpoint={tmp / 'run' / 'tacpromp.ckpt'}", "target.index=0",
                   "output=touch.npz", "execute=true", "eval.controller=touch",
                   f"run_dir={tmp / 'touch'}", config="infer")
    out = infer(cfg)
    assert seen["controller"] == "touch"
    with np.load(out["output"], allow_pickle=False) as z:
        np.testing.assert_array_equal(np.asarray(seen["touch_target"]), z["mean"][-1, :15])
    assert "arm_position_cm" in out["errors"] or out["errors"]["failure"]
