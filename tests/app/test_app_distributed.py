"""A 2-process DDP (gloo, CPU) EM fit equals the single-process fit."""
import os
import runpy
import subprocess
import sys
from pathlib import Path

import torch

from tacpromp_torch import TacProMPMixture

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "ddp_fit.py"


def test_two_process_ddp_fit_equals_single_process_fit(tmp_path):
    fit = runpy.run_path(str(SCRIPT))            # CONFIG and demos() of the DDP script
    out = tmp_path / "ddp.pt"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.run([sys.executable, str(SCRIPT), str(out), "2"],
                          capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    saved = torch.load(out, weights_only=True)
    assert saved["world_size"] == 2
    single = TacProMPMixture(**fit["CONFIG"]).fit(fit["demos"]())
    ddp = TacProMPMixture(**fit["CONFIG"])
    ddp.load_state_dict(saved["state_dict"])
    assert saved["n_iter"] == single.n_iter_
    for name in ("mean", "core", "log_weights", "factor"):
        diff = (getattr(ddp, name) - getattr(single, name)).abs().max()
        assert float(diff) < 1e-8, (name, float(diff))
