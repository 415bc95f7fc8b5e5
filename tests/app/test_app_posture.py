"""``eval.posture_prior``: every execution's IK ends near the demonstrated grasp posture of the
chosen interaction (the medoid of its training demos' final arm joints), passed to
``sim.executor.execute(posture=...)``; the default of every experiment since 2026-12-22 #14."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from tests.app.conftest import synthetic_evaluation


def _dataset(finals, labels):
    from tacpromp_torch import Demonstration
    from tacpromp_torch.data import DemoDataset
    demos = []
    for q, lab in zip(finals, labels):
        joints = np.tile(np.asarray(q, dtype=float), (4, 1))
        joints[0] = 0.0                                  # only the final joints count
        demos.append(Demonstration({"arm_joints": joints, "tactile": np.zeros((4, 15))},
                                   int(lab), 0))
    return DemoDataset(demos, {})


def _record_postures(monkeypatch) -> list:
    """The executor replaced by one that holds at the rest posture and records each job's
    ``posture``: the list it records into."""
    import sim.executor
    from sim.executor import ExecutionResult
    from sim.kinematics import forward_kinematics
    from sim.robot import ARM_HOME
    seen = []

    def fake_execute(scene, arm, hand, **kw):
        seen.append(kw.get("posture"))
        q = np.tile(ARM_HOME, (len(arm), 1))
        return ExecutionResult(np.zeros((len(arm), 15)), np.zeros((len(arm), 5)), q,
                               forward_kinematics(torch.as_tensor(q)).numpy(), True, None, {})
    monkeypatch.setattr(sim.executor, "execute", fake_execute)
    return seen


def test_the_posture_is_each_interactions_medoid_of_final_joints():
    """Brute force: the demo posture with the least summed max-joint distance to the others of
    its interaction (and of all demos, under None); a mean of two IK branches would be
    neither, the medoid is one of the demos' own postures."""
    from tacpromp_app.evaluation import grasp_postures
    rng = np.random.default_rng(0)
    finals = rng.normal(size=(9, 7))
    finals[:4, 6] += 5.0                          # interaction 0: two wrist windings
    labels = [0, 0, 0, 0, 1, 1, 1, 2, 2]
    got = grasp_postures(_dataset(finals, labels))

    def brute(q):
        costs = [sum(np.abs(a - b).max() for b in q) for a in q]
        return q[int(np.argmin(costs))]
    assert np.array_equal(got[None], brute(finals))
    for lab in (0, 1, 2):
        q = finals[np.array(labels) == lab]
        assert np.array_equal(got[lab], brute(q))
        assert any(np.array_equal(got[lab], x) for x in q)


def test_demos_without_joints_give_no_posture():
    """A user's own demos recorded as poses only: no demonstrated posture (the evaluation then
    says so and executes as without the prior)."""
    from tacpromp_app.evaluation import grasp_postures
    from tacpromp_torch import Demonstration
    from tacpromp_torch.data import DemoDataset
    ds = DemoDataset([Demonstration({"tactile": np.zeros((4, 15))}, 0, 0)], {})
    assert grasp_postures(ds) is None and grasp_postures(None) is None


def test_a_bad_posture_is_refused_before_anything_runs():
    from sim.executor import execute
    from sim.robot import ARM_HOME
    q = np.tile(ARM_HOME, (5, 1))
    for bad in (np.zeros(6), np.full(7, np.nan)):
        with pytest.raises(ValueError, match="posture"):
            execute({}, q, np.zeros((5, 5)), arm_kind="joints", posture=bad)


@pytest.mark.parametrize("prior", [False, True])
def test_every_execution_gets_its_interactions_posture(compose_cfg, tmp_path, monkeypatch,
                                                       prior):
    """With the prior each job carries the posture of the interaction its component maps to
    (ProMPs: of all demos); without, none."""
    from tacpromp_app.config import validate
    from tacpromp_app.console import Console
    from tacpromp_app.evaluation import evaluate, grasp_postures

    seen = _record_postures(monkeypatch)
    demos, labels, test, test_demos, models = synthetic_evaluation()
    rng = np.random.default_rng(1)
    train = _dataset(rng.normal(size=(len(labels), 7)), labels)
    cfg = validate(compose_cfg("+exp=hardness", "model.num_steps=30", "progress_bar=false",
                               "eval.workers=1", f"eval.posture_prior={str(prior).lower()}"))
    with Console(tmp_path / "eval.log", verbose=False, progress=False) as con:
        ev = evaluate(cfg, models, demos, labels, test, test_demos, con, train_ds=train)
    assert seen
    if not prior:
        assert all(p is None for p in seen)
        return
    assert "recorded no arm joints" not in (tmp_path / "eval.log").read_text()
    want = grasp_postures(train)
    rows = [r for r in ev["per_demo"]]
    assert len(rows) == len(seen)
    for r, p in zip(rows, seen):
        key = None if r["model"] == "promp" else r["interaction"]
        assert np.array_equal(p, want.get(key, want[None]))


@pytest.mark.parametrize("exp", ["hardness", "multi_object", "hardness_moved",
                                 "multi_object_moved"])
def test_the_prior_is_every_experiments_default(compose_cfg, exp):
    from tacpromp_app.config import validate
    assert validate(compose_cfg(f"+exp={exp}")).eval.posture_prior is True
    off = validate(compose_cfg(f"+exp={exp}", "eval.posture_prior=false"))
    assert off.eval.posture_prior is False


@pytest.mark.parametrize("exp,acts", [("hardness", False), ("multi_object", False),
                                      ("hardness_moved", True), ("multi_object_moved", True)])
def test_the_grasp_guard_acts_where_the_transit_guard_does(compose_cfg, exp, acts):
    """eval.guard_grasp is every experiment's default since session #18, and the other
    grasp-posture branches go to the executions only with the transit guard (the moved
    scenes): the fixed scenes' executions get the posture alone, as before."""
    from tacpromp_app.config import executor_options, grasp_branches, validate
    cfg = validate(compose_cfg(f"+exp={exp}"))
    assert cfg.eval.guard_grasp is True and executor_options(cfg)["guard_grasp"] is True
    assert grasp_branches(cfg) is acts and executor_options(cfg)["guard"] is acts
    off = validate(compose_cfg(f"+exp={exp}", "eval.guard_grasp=false"))
    assert grasp_branches(off) is False and executor_options(off)["guard_grasp"] is False


@pytest.mark.parametrize("exp", ["hardness", "multi_object", "hardness_moved",
                                 "multi_object_moved"])
def test_late_bridges_are_checked_by_default(compose_cfg, exp):
    """eval.guard_late_bridges is every experiment's default since session #19 and reaches the
    executor (where it acts only inside the transit guard: the moved scenes)."""
    from tacpromp_app.config import executor_options, validate
    cfg = validate(compose_cfg(f"+exp={exp}"))
    assert cfg.eval.guard_late_bridges is True
    assert executor_options(cfg)["guard_late_bridges"] is True
    off = validate(compose_cfg(f"+exp={exp}", "eval.guard_late_bridges=false"))
    assert executor_options(off)["guard_late_bridges"] is False


def test_without_recorded_joints_the_evaluation_says_so_and_goes_on(compose_cfg, tmp_path,
                                                                   monkeypatch):
    from tacpromp_app.config import validate
    from tacpromp_app.console import Console
    from tacpromp_app.evaluation import evaluate
    seen = _record_postures(monkeypatch)
    demos, labels, test, test_demos, models = synthetic_evaluation()
    cfg = validate(compose_cfg("+exp=hardness", "model.num_steps=30", "progress_bar=false",
                               "eval.workers=1"))
    with Console(tmp_path / "eval.log", verbose=False, progress=False) as con:
        evaluate(cfg, models, demos, labels, test, test_demos, con, train_ds=test)
    assert seen and all(p is None for p in seen)
    assert "recorded no arm joints" in (tmp_path / "eval.log").read_text()
