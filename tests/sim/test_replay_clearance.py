"""scripts/replay_execution.py's ``--clearance`` (``command_clearance``): the hand's and the arm's
nearest distance to each object along a commanded path, against the executor's own collision
checks (PyBullet's closest points through ``path_hits`` and ``arm_hits``)."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet")
sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "scripts"))
from replay_execution import command_clearance  # noqa: E402


@pytest.fixture(scope="module")
def world(scene_world):
    with scene_world("hardness") as w:
        yield w


def test_the_clearance_agrees_with_the_executors_own_checks(world, first_demo):
    """At a recorded demo's joints and hand: a step has a distance under the transit guard's
    margin exactly where ``path_hits`` (every robot link) flags it, an arm distance <= 0
    exactly where ``arm_hits`` does, and at the demo's last step the hand is on the toy it
    grasps (within 1 cm)."""
    from sim.executor import GUARD_MARGIN, arm_hits, path_hits
    demo = first_demo(world, 0, tries=8)
    q = np.asarray(demo.arrays["arm_joints"], dtype=float)
    hand = np.asarray(demo.arrays["hand"], dtype=float)
    world.p.restoreState(world.state_id)
    steps = list(range(0, len(q), 3)) + [len(q) - 1]
    rows = command_clearance(world, q, hand, steps)
    assert [r["step"] for r in rows] == steps
    near = [r["step"] for r in rows
            if any(cm < GUARD_MARGIN * 100 for obj, parts in r.items() if obj != "step"
                   for cm, _ in parts.values())]
    inside = [r["step"] for r in rows
              if any(parts["arm"][0] <= 0 for obj, parts in r.items()
                     if obj != "step" and "arm" in parts)]
    assert near == path_hits(world, q, hand, steps, margin=GUARD_MARGIN)
    assert inside == arm_hits(world, q, hand, steps, margin=0.0)
    assert near                                  # the grasp is near the toy
    last = rows[-1][world.scene.interactions[0].object]["hand"]
    assert last[0] < 1.0 and not last[1].startswith("panda_link")
