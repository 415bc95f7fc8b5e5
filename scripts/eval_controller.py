"""Re-evaluate a finished run's fitted models with another executor controller.

    python scripts/eval_controller.py RUN_DIR --controller touch --rows tacpromp --out touch.json

Loads ``RUN_DIR/config.yaml`` and the run's checkpoints (``tacpromp.ckpt``, ``promp.ckpt``),
reads the same train and test datasets, and runs :func:`tacpromp_app.evaluation.evaluate` with
``eval.controller`` (and, with ``--rows``, ``eval.rows``) replaced: the same models, test
demos, noise and seeds as the run's own table, only the executor's controller differs (e.g.
``touch``: the touch-driven final closure, beyond the paper). Writes the table and the
per-demo rows as JSON (``--out``), prints the table's ATRE, Delta_a^p and failures.
"""
from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir")
    ap.add_argument("--controller", default="touch",
                    help="position | inverse_dynamics | touch (sim.executor.execute)")
    ap.add_argument("--rows", nargs="*", default=None, help="rows to run (default: the run's)")
    ap.add_argument("--out", default=None, help="write the results here (JSON; the "
                    "simulator's and the evaluation's log beside it, .log)")
    args = ap.parse_args(argv)

    import torch
    from omegaconf import OmegaConf

    from tacpromp_app.console import Console
    from tacpromp_app.datasets import read_demos
    from tacpromp_app.evaluation import evaluate
    from tacpromp_app.train import read_checkpoint
    torch.set_num_threads(1)
    run = Path(args.run_dir)
    cfg = OmegaConf.load(run / "config.yaml")
    results = json.loads((run / "results.json").read_text())
    cfg.eval.controller = args.controller
    if args.rows is not None:
        cfg.eval.rows = list(args.rows)
    models = {}
    for name in ("tacpromp", "promp", "tacpromp_context"):
        if (run / f"{name}.ckpt").is_file():
            models[name] = read_checkpoint(run / f"{name}.ckpt")[0]
    layout = cfg.model.layout
    train_ds, demos = read_demos(results["train_dataset"], layout, cfg.data.arm)
    test_ds, test_demos = read_demos(results["test_dataset"], layout, cfg.data.arm)
    log = Path(args.out).with_suffix(".log") if args.out else run / f"eval_{args.controller}.log"
    with warnings.catch_warnings(), Console(log, verbose=False, progress=False) as con:
        warnings.simplefilter("ignore")
        ev = evaluate(cfg, models, demos, train_ds.labels, test_ds, test_demos, con,
                      train_ds=train_ds)
    out = {"run_dir": str(run), "controller": args.controller, "table": ev["table"],
           "per_demo": ev["per_demo"], "train_dataset": results["train_dataset"],
           "test_dataset": results["test_dataset"]}
    for row, entry in ev["table"].items():
        print(f"{row} ({args.controller}): ATRE {entry['tactile_N']} N, Delta_a^p "
              f"{entry['arm_position_cm']} cm, failures {entry['failures']}/{entry['n_test']}, "
              f"recognition {entry['recognition_rate']}")
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    return out


if __name__ == "__main__":
    main()
