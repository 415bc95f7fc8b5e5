"""scripts/replay_execution.py on the tiny main job's run: the replayed execution is the one the
evaluation ran (its failure, and its final error as results.json holds it, to 10 nm: the two
reach the flange position by different routes)."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

pytest.importorskip("pybullet")
sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "scripts"))
from replay_execution import replay  # noqa: E402


@pytest.mark.parametrize("row,demo", [("tacpromp", 0), ("tacpromp_start", 1), ("promp", 1)])
def test_replay_reproduces_the_evaluations_execution(trained, row, demo):
    tmp, _, results, _ = trained
    out = replay(tmp / "run", row, demo)
    logged = next(d for d in results["per_demo"] if d["model"] == row and d["demo"] == demo)
    assert out["failure"] == logged["failure"]
    assert out["final_position_error_cm"] == pytest.approx(logged["arm_position_cm"], abs=1e-6)
    assert len(out["command_to_execution_cm_per_tenth"]) == 10
    assert all(v >= 0 for v in out["contacts_at_end_N"].values())


def test_replay_refuses_an_unknown_row(trained):
    tmp, _, _, _ = trained
    with pytest.raises(SystemExit, match="--row must be one of"):
        replay(tmp / "run", "tacpromp_everything", 0)
