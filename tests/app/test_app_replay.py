"""scripts/replay_execution.py on the tiny main job's run: the replayed execution is the one the
evaluation ran (its failure, and its final error as results.json holds it, to 10 nm: the two
reach the flange position by different routes)."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

pytest.importorskip("pybullet")
sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "scripts"))
from replay_execution import command_gap_tenths, replay  # noqa: E402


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


def test_the_command_gap_compares_a_slowed_motion_at_its_executed_steps():
    """A slowed (retimed) execution has more executed steps than motion steps: the command is
    compared with the arm at every executed step, not with the motion-step readback."""
    import numpy as np
    from sim.executor import ExecutionResult
    from sim.robot import ARM_HOME
    T, extra_steps = 20, 13
    command = np.array(ARM_HOME) + np.linspace(0, 1, T + extra_steps)[:, None] * 0.5
    at_motion = command[np.linspace(0, T + extra_steps - 1, T).round().astype(int)]
    res = ExecutionResult(np.zeros((T, 15)), np.zeros((T, 5)), at_motion, np.zeros((T, 7)), True,
                          None, {"arm_command": command,
                                 "retimed": {"arm_joints": command.copy()}})
    assert command_gap_tenths(res) == pytest.approx([0.0] * 10, abs=1e-9)
    lagging = command.copy()
    lagging[10:, 0] -= 0.05                      # joint 1 behind its command from step 10 on
    res.extra["retimed"]["arm_joints"] = lagging
    gaps = command_gap_tenths(res)
    assert gaps[0] == pytest.approx(0.0, abs=1e-9) and min(gaps[4:]) > 1.0
    plain = ExecutionResult(np.zeros((T, 15)), np.zeros((T, 5)), at_motion, np.zeros((T, 7)),
                            True, None, {"arm_command": at_motion})
    assert command_gap_tenths(plain) == pytest.approx([0.0] * 10, abs=1e-9)
