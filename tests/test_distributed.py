"""A 2-process DDP (gloo, CPU) EM fit equals the single-process fit."""
import os
import subprocess
import sys
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE / "scripts"))
from ddp_fit import CONFIG, demos  # noqa: E402
from tacpromp_torch import TacProMPMixture  # noqa: E402


def test_two_process_ddp_fit_equals_single_process_fit(tmp_path):
    out = tmp_path / "ddp.pt"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.run([sys.executable, str(HERE / "scripts" / "ddp_fit.py"), str(out), "2"],
                          capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    saved = torch.load(out, weights_only=True)
    assert saved["world_size"] == 2
    single = TacProMPMixture(**CONFIG).fit(demos())
    ddp = TacProMPMixture(**CONFIG)
    ddp.load_state_dict(saved["state_dict"])
    assert saved["n_iter"] == single.n_iter_
    for name in ("mean", "core", "log_weights", "factor"):
        diff = (getattr(ddp, name) - getattr(single, name)).abs().max()
        assert float(diff) < 1e-8, (name, float(diff))
