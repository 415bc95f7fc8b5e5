"""infer(cfg): the motion for a desired tactile response, from a train() checkpoint."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from tacpromp_app.infer import infer


def test_infer_writes_the_inferred_trajectory(trained, make_cfg):
    tmp, _, _ = trained
    cfg = make_cfg(tmp, f"checkpoint={tmp / 'run' / 'tacpromp.ckpt'}", "target.index=1",
                   "output=inf.npz", "execute=true", "render=true", config="infer")
    out = infer(cfg, log=lambda *a: None)
    assert "arm_position_cm" in out["errors"] or out["errors"]["failure"]
    for picture in out.get("pictures", []):
        assert Path(picture).stat().st_size > 1000
    with np.load(out["output"], allow_pickle=False) as z:
        assert z["mean"].shape == (50, 27) and z["variance"].shape == (50, 27)
        assert np.isfinite(z["mean"]).all()
        q = z["mean"][:, 23:27]
        np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-9)
