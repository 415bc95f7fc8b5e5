"""Where the failed executions of finished runs began: which object moved first, at which step.

    python scripts/failure_onsets.py RUN_DIR [RUN_DIR ...] [--rows tacpromp_context ...]
        [--approach 0.4] [--scene conf/scene/multi_object.yaml]

Reads each run's ``results.json``: for every failed execution whose component was the right
interaction (a misrecognition fails for another reason), the first step at which an object had
moved 1 cm or turned 10 deg (``object_moved``, written by ``sim.executor``), whether it was the
grasp's own object, and whether the executor bridged IK-unreachable waypoints in joint space
(``bridged``). Steps before ``--approach`` (a phase, default 0.4: the demonstrator's transit
ends there) count as the transit, later ones as the approach and the closure. Prints one line
per execution and the totals, and returns them.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]


def onsets(results: dict, objects: list[str], rows: list[str] | None = None,
           approach: float = 0.4) -> list[dict]:
    """The failures of ``results`` (a results.json) with the right component, where each began.
    ``objects``: the object of each interaction (by label)."""
    out = []
    for d in results["per_demo"]:
        if rows and d["model"] not in rows:
            continue
        if not d.get("failure") or d.get("interaction") != d["label"] or not d.get("object_moved"):
            continue
        moved = d["object_moved"]
        first = min(moved, key=moved.get)
        steps = d.get("executed_steps") or 0
        step = moved[first]
        out.append({"model": d["model"], "demo": d["demo"], "failure": d["failure"],
                    "target": objects[d["label"]], "first_moved": first, "step": step,
                    "transit": bool(steps) and step < approach * steps,
                    "bridged": bool(d.get("bridged"))})
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--rows", nargs="*", default=None, help="rows to read (default: every row)")
    ap.add_argument("--approach", type=float, default=0.4,
                    help="phase where the transit ends (default 0.4)")
    ap.add_argument("--scene", default=None, help="the scene's yaml (default: each run's "
                    "config.yaml)")
    args = ap.parse_args(argv)
    rows = []
    for run in args.runs:
        run = Path(run)
        path = run / "results.json"
        if not path.is_file():
            raise SystemExit(f"error: {path} not found (a finished train.py run directory?)")
        if args.scene:
            scene = yaml.safe_load(Path(args.scene).read_text())
        else:
            scene = yaml.safe_load((run / "config.yaml").read_text())["scene"]
        objects = [i["object"] for i in scene["interactions"]]
        found = onsets(json.loads(path.read_text()), objects, args.rows, args.approach)
        for r in found:
            print(f"{run.name} {r['model']} demo {r['demo']}: {r['failure']}; first moved "
                  f"{r['first_moved']} at step {r['step']} "
                  f"({'transit' if r['transit'] else 'approach/closure'}"
                  f"{', bridged' if r['bridged'] else ''}; target {r['target']})")
        rows += found
    transit = [r for r in rows if r["transit"]]
    late = [r for r in rows if not r["transit"]]
    totals = {"failures": len(rows), "transit": len(transit),
              "transit_other_object": sum(r["first_moved"] != r["target"] for r in transit),
              "transit_bridged": sum(r["bridged"] for r in transit),
              "approach": len(late),
              "approach_target": sum(r["first_moved"] == r["target"] for r in late)}
    print(f"{totals['failures']} failures with the right component: {totals['transit']} began "
          f"in the transit ({totals['transit_other_object']} on another object, "
          f"{totals['transit_bridged']} bridged), {totals['approach']} at the approach or "
          f"closure ({totals['approach_target']} on the grasp's own object)")
    return {"rows": rows, "totals": totals}


if __name__ == "__main__":
    main()
