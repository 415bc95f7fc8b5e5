"""scripts/joint_tracking.py: a joint that jumps to speed lags its command; a smooth turn of the
same size is followed closely (PyBullet's own joint states against the command)."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

pytest.importorskip("pybullet")
sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "scripts"))
from joint_tracking import main  # noqa: E402


def test_a_jump_to_speed_lags_and_a_smooth_turn_does_not():
    out = main(["--joints", "7", "--amplitude", "0.5"])
    lag = out[7]
    assert lag["smooth"] < 0.02 < lag["abrupt"]
