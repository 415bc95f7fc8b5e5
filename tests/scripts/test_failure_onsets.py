"""scripts/failure_onsets.py on a hand-made results.json: which failures count, and where."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "scripts"))
from failure_onsets import main, onsets  # noqa: E402

OBJECTS = ["bottle", "carton"]


def _row(model, demo, label, interaction, failure, moved, bridged=()):
    return {"model": model, "demo": demo, "label": label, "interaction": interaction,
            "failure": failure, "object_moved": moved, "executed_steps": 200,
            "bridged": list(bridged)}


RESULTS = {"per_demo": [
    _row("tacpromp_context", 0, 0, 0, "carton knocked over", {"carton": 50, "bottle": 90},
         [[0, 20]]),                                       # transit, another object, bridged
    _row("tacpromp_context", 1, 1, 1, "carton knocked over", {"carton": 120}),   # approach
    _row("tacpromp_context", 2, 0, 1, "held the carton, not the bottle", {"bottle": 30}),
    _row("tacpromp_context", 3, 1, 1, None, {}),                                # held
    _row("tacpromp", 4, 0, 0, "bottle knocked over", {"bottle": 79}),           # transit, own
]}


def test_onsets_counts_right_component_failures_by_where_they_began(tmp_path):
    found = onsets(RESULTS, OBJECTS)
    assert [(r["demo"], r["first_moved"], r["step"], r["transit"], r["bridged"])
            for r in found] == [(0, "carton", 50, True, True), (1, "carton", 120, False, False),
                                (4, "bottle", 79, True, False)]
    assert [r["demo"] for r in onsets(RESULTS, OBJECTS, rows=["tacpromp"])] == [4]
    assert [r["transit"] for r in onsets(RESULTS, OBJECTS, approach=0.3)] == [True, False, False]
    run = tmp_path / "run"
    run.mkdir()
    (run / "results.json").write_text(json.dumps(RESULTS))
    (run / "config.yaml").write_text(yaml.safe_dump(
        {"scene": {"interactions": [{"object": o} for o in OBJECTS]}}))
    totals = main([str(run)])["totals"]
    assert totals == {"failures": 3, "transit": 2, "transit_other_object": 1,
                      "transit_bridged": 1, "approach": 1, "approach_target": 1}
    with pytest.raises(SystemExit, match="results.json not found"):
        main([str(tmp_path / "nothing")])
