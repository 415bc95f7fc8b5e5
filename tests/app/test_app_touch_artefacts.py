"""Executions whose sensors read force that is not touch (sim.tactile's judgement) are counted
per row and named in results.md and on the console, without changing a measure or a failure."""
from __future__ import annotations

import numpy as np
import torch

from tests.app.conftest import synthetic_evaluation


def test_touch_artefacts_are_counted_and_reported_not_failed(compose_cfg, tmp_path, monkeypatch):
    import sim.executor
    from sim.executor import ExecutionResult
    from sim.kinematics import forward_kinematics
    from sim.robot import ARM_HOME
    from tacpromp_app.config import validate
    from tacpromp_app.console import Console
    from tacpromp_app.evaluation import evaluate, score_execution
    from tacpromp_app.report import console_table, results_markdown

    events = [[150, 1, 389.0, "above the motors' ceiling 30.0 N"], [151, 1, 390.0, "x"],
              [152, 1, 391.0, "x"], [153, 1, 392.0, "x"]]

    def held(t: int, odd: bool) -> ExecutionResult:
        q = np.tile(ARM_HOME, (t, 1))
        pose = forward_kinematics(torch.as_tensor(q)).numpy()
        return ExecutionResult(np.zeros((t, 15)), np.zeros((t, 5)), q, pose, True, None,
                               {"touch_artefacts": events if odd else []})

    demos, labels, test, test_demos, models = synthetic_evaluation()
    truth = models["tacpromp"].preprocess(test_demos)[0]
    s_star = test_demos[0][-1, :15]
    layout = models["tacpromp"].layout
    plain, odd = (score_execution("pose", truth[0], s_star, held(30, o), layout)
                  for o in (False, True))
    assert odd["touch_artefacts"] == {"count": 4, "first": events[:3]}
    assert plain["touch_artefacts"] == {"count": 0, "first": []}
    assert odd["failure"] is None and all(odd[m] == plain[m] for m in plain
                                          if m != "touch_artefacts")
    calls = []

    def fake_execute(scene, arm, hand, **kw):         # every third execution reads artefacts
        calls.append(1)
        return held(len(arm), len(calls) % 3 == 0)
    monkeypatch.setattr(sim.executor, "execute", fake_execute)
    cfg = validate(compose_cfg("+exp=hardness", "model.num_steps=30", "progress_bar=false",
                               "eval.workers=1"))             # in this process: calls counted
    with Console(tmp_path / "eval.log", verbose=False, progress=False) as con:
        ev = evaluate(cfg, models, demos, labels, test, test_demos, con)
    for name, entry in ev["table"].items():
        rows = [r for r in ev["per_demo"] if r["model"] == name]
        assert entry["touch_artefacts"] == sum(r["touch_artefacts"]["count"] > 0 for r in rows)
        assert entry["failures"] == 0
    assert sum(e["touch_artefacts"] for e in ev["table"].values()) == len(calls) // 3 > 0
    results = {"experiment": "x", "n_components": 3, "n_components_rule": "given",
               "table": ev["table"], "per_demo": ev["per_demo"], "scored": ev["scored"],
               "paper": None, "loocv": {"n_components": []}}
    assert "| executions reading force that is not touch |" in results_markdown(results)
    assert any(line.startswith("note: executions reading force that is not touch")
               for line in console_table(results))
    for e in ev["table"].values():
        e["touch_artefacts"] = 0
    assert "not touch" not in results_markdown(results)
    assert not any("not touch" in line for line in console_table(results))
