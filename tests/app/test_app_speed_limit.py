"""The evaluation passes the joint speed limit (eval.max_joint_speed) and the transit guard to
every execution of every row, and counts the executions the limit slowed."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from tests.app.conftest import synthetic_evaluation


@pytest.mark.parametrize("limit", [None, 2.5])
def test_every_execution_gets_the_limit_and_slowed_ones_are_counted(compose_cfg, tmp_path,
                                                                    monkeypatch, limit):
    import sim.executor
    from sim.executor import ExecutionResult
    from sim.kinematics import forward_kinematics
    from sim.robot import ARM_HOME
    from tacpromp_app.config import validate
    from tacpromp_app.console import Console
    from tacpromp_app.evaluation import evaluate
    from tacpromp_app.report import results_markdown

    seen = []

    def fake_execute(scene, arm, hand, **kw):         # every second execution is slowed
        seen.append((kw.get("max_joint_speed"), kw.get("guard")))
        t = len(arm)
        q = np.tile(ARM_HOME, (t, 1))
        extra = {}
        if kw.get("max_joint_speed") is not None:
            extra["retimed"] = {"executed_steps": t + (7 if len(seen) % 2 == 0 else 0)}
        return ExecutionResult(np.zeros((t, 15)), np.zeros((t, 5)), q,
                               forward_kinematics(torch.as_tensor(q)).numpy(), True, None, extra)
    monkeypatch.setattr(sim.executor, "execute", fake_execute)
    demos, labels, test, test_demos, models = synthetic_evaluation()
    over = ["+exp=hardness", "model.num_steps=30", "progress_bar=false", "eval.workers=1",
            "eval.transit_guard=true"]
    over += [f"eval.max_joint_speed={'null' if limit is None else limit}"]
    cfg = validate(compose_cfg(*over))
    with Console(tmp_path / "eval.log", verbose=False, progress=False) as con:
        ev = evaluate(cfg, models, demos, labels, test, test_demos, con)
    assert seen and all(s == (limit, True) for s in seen)
    slowed = sum(e["slowed"] for e in ev["table"].values())
    assert slowed == (len(seen) // 2 if limit is not None else 0)
    for name, entry in ev["table"].items():
        rows = [r for r in ev["per_demo"] if r["model"] == name]
        assert entry["slowed"] == sum(r.get("executed_steps_retimed", 0) > r["executed_steps"]
                                      for r in rows)
    results = {"experiment": "x", "n_components": 3, "n_components_rule": "given",
               "table": ev["table"], "per_demo": ev["per_demo"], "scored": ev["scored"],
               "paper": None, "loocv": {"n_components": []}}
    assert ("slowed by the joint speed" in results_markdown(results)) == bool(slowed)


def test_the_default_limit_is_the_configs(compose_cfg):
    from tacpromp_app.config import validate
    cfg = validate(compose_cfg("+exp=hardness"))
    assert cfg.eval.max_joint_speed == 6.0 and cfg.eval.transit_guard is False


@pytest.mark.parametrize("exp,guard", [("hardness", False), ("multi_object", False),
                                       ("hardness_moved", True), ("multi_object_moved", True)])
def test_the_moved_scenes_guard_the_transit_and_the_fixed_ones_do_not(compose_cfg, exp, guard):
    """The moved experiments (motion capture measures the objects) execute every row with the
    transit guard; the paper's fixed scenes without it; an override still wins."""
    from tacpromp_app.config import executor_options, validate
    cfg = validate(compose_cfg(f"+exp={exp}"))
    assert cfg.eval.transit_guard is guard and executor_options(cfg)["guard"] is guard
    off = validate(compose_cfg(f"+exp={exp}", f"eval.transit_guard={str(not guard).lower()}"))
    assert executor_options(off)["guard"] is (not guard)
    # the guard's bridges from a faded start (session #16) are on wherever the guard is, and
    # an override turns them off; the static check stays opt-in
    assert executor_options(cfg)["guard_bridges"] is True
    assert executor_options(cfg)["guard_static"] is False
    nob = validate(compose_cfg(f"+exp={exp}", "eval.guard_bridges=false"))
    assert executor_options(nob)["guard_bridges"] is False


@pytest.mark.parametrize("how", ["fade", "nullspace"])
def test_every_execution_gets_the_start_connection_and_joined_ones_are_counted(
        compose_cfg, tmp_path, monkeypatch, how):
    """eval.start_connect reaches every execution; with nullspace the executions whose start
    joined (an int in extra) are counted per row and shown in results.md; the default
    (fade) adds nothing to results.json."""
    import sim.executor
    from sim.executor import ExecutionResult
    from sim.kinematics import forward_kinematics
    from sim.robot import ARM_HOME
    from tacpromp_app.config import validate
    from tacpromp_app.console import Console
    from tacpromp_app.evaluation import evaluate
    from tacpromp_app.report import results_markdown

    seen = []

    def fake_execute(scene, arm, hand, **kw):   # every third execution joined, others faded
        seen.append(kw.get("start_connect"))
        t = len(arm)
        q = np.tile(ARM_HOME, (t, 1))
        extra = {}
        if kw.get("start_connect") == "nullspace":
            extra["start_connect"] = 12 if len(seen) % 3 == 0 else "fade"
        return ExecutionResult(np.zeros((t, 15)), np.zeros((t, 5)), q,
                               forward_kinematics(torch.as_tensor(q)).numpy(), True, None, extra)
    monkeypatch.setattr(sim.executor, "execute", fake_execute)
    demos, labels, test, test_demos, models = synthetic_evaluation()
    cfg = validate(compose_cfg("+exp=hardness", "model.num_steps=30", "progress_bar=false",
                               "eval.workers=1", f"eval.start_connect={how}"))
    with Console(tmp_path / "eval.log", verbose=False, progress=False) as con:
        ev = evaluate(cfg, models, demos, labels, test, test_demos, con)
    assert seen and all(s == how for s in seen)
    if how == "fade":
        assert not any("start_connected" in e for e in ev["table"].values())
        assert not any("start_connect" in r for r in ev["per_demo"])
    else:
        assert sum(e["start_connected"] for e in ev["table"].values()) == len(seen) // 3
    results = {"experiment": "x", "n_components": 3, "n_components_rule": "given",
               "table": ev["table"], "per_demo": ev["per_demo"], "scored": ev["scored"],
               "paper": None, "loocv": {"n_components": []}}
    assert ("joined the motion in the null space" in results_markdown(results)) == \
        (how == "nullspace")


def test_an_unknown_start_connection_is_a_config_error(compose_cfg):
    from tacpromp_app.config import ConfigError, validate
    with pytest.raises(ConfigError, match="eval.start_connect"):
        validate(compose_cfg("+exp=hardness", "eval.start_connect=teleport"))
    assert validate(compose_cfg("+exp=hardness")).eval.start_connect == "fade"


def test_the_acceleration_limit_reaches_every_execution_or_is_refused(compose_cfg):
    """``eval.max_joint_accel`` goes to the executor's options (25 rad/s^2 by default, in every
    experiment; ``null`` turns it off); a limit the executor cannot use is refused there,
    naming it."""
    from sim.executor import execute
    from sim.robot import ARM_HOME
    from tacpromp_app.config import executor_options, validate
    for exp in ("hardness", "multi_object", "hardness_moved", "multi_object_moved"):
        assert executor_options(validate(compose_cfg(f"+exp={exp}")))["max_joint_accel"] == 25.0
    off = validate(compose_cfg("+exp=hardness", "eval.max_joint_accel=null"))
    assert executor_options(off)["max_joint_accel"] is None
    cfg = validate(compose_cfg("+exp=hardness", "eval.max_joint_accel=10"))
    assert executor_options(cfg)["max_joint_accel"] == 10.0
    q = np.tile(ARM_HOME, (5, 1))
    with pytest.raises(ValueError, match="max_joint_accel needs max_joint_speed"):
        execute({}, q, np.zeros((5, 5)), arm_kind="joints", max_joint_accel=25.0)
