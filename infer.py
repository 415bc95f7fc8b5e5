"""Infer the arm and hand motion for a desired tactile response with a trained checkpoint.

    python infer.py +exp=hardness checkpoint=outputs/DATE/TIME/tacpromp.ckpt target.index=3
    python infer.py ... execute=true render=true

The desired response is the final tactile state of a demonstration: one of the scene's test
demos (default) or of any dataset (``target.dataset=DIR``). Writes the posterior mean and variance
of every channel to ``output`` (.npz); with ``execute=true`` runs the posterior mean in the
simulation and reports ATRE (eq. 11) and the robot RMSE (eq. 12). ``infer(cfg)`` is the library call.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from tacpromp_torch import load_dataset
from tacpromp_torch.checkpoint import atomic_write, load_checkpoint


def infer(cfg: DictConfig, log=print) -> dict:
    """Returns {"mean", "variance" (T, D) numpy, "component", "component_probs", "errors"?,
    "output": path}."""
    import train as _train

    torch.set_num_threads(int(cfg.trainer.threads))
    model, extra = load_checkpoint(cfg.checkpoint)
    arm_kind = extra.get("arm", cfg.data.arm)
    run_dir = _train.run_directory(cfg)
    run_dir.mkdir(parents=True, exist_ok=True)
    if cfg.target.dataset:
        ds = load_dataset(cfg.target.dataset)
    else:
        ds = load_dataset(_train.dataset_path(cfg, "test"))
    sources = {"arm": "arm_pose" if arm_kind == "pose" else "arm_joints"}
    demos = ds.trajectories(dict(model.layout.sizes), sources)
    i = int(cfg.target.index)
    if not 0 <= i < len(demos):
        raise ValueError(f"target.index={i} is out of range: the dataset has {len(demos)} demos")
    tac, hand, arm = (model.layout.slices[g] for g in ("tactile", "hand", "arm"))
    s_star = demos[i][-1, tac].to(model.mean)
    post = model.condition({"tactile": s_star}, at=-1)
    out = {"mean": post.mean.detach().cpu().numpy(), "variance": post.variance.cpu().numpy(),
           "component": int(post.component),
           "component_probs": post.component_probs.cpu().numpy(),
           "desired_tactile_mN": s_star.cpu().numpy()}
    log(f"desired tactile response: demo {i} of {len(demos)}; most probable component "
        f"{out['component']} (p = {float(post.component_probs.max()):.3f})")
    if cfg.execute or cfg.render:
        from sim.executor import execute
        res = execute(cfg.scene, out["mean"][:, arm], out["mean"][:, hand], arm_kind=arm_kind,
                      sensor_noise=cfg.data.sensor_noise, seed=int(ds.demos[i].seed),
                      controller=cfg.eval.controller)
        arrays = ds.demos[i].arrays
        truth = model.preprocess([demos[i]])[0][0]
        if "hand_measured" in arrays:  # compare robot states with robot states
            truth = model.preprocess(ds.trajectories(
                dict(model.layout.sizes), {**sources, "hand": "hand_measured"})[i:i + 1])[0][0]
        errors = _train.score_execution(arm_kind, truth, s_star, res, model.layout)
        errors["grasped"] = bool(res.grasped)
        if len(res.arm_joints):
            out["executed_tactile_mN"] = res.tactile
            out["executed_arm_joints"] = res.arm_joints
            out["executed_hand"] = res.hand
        out["errors"] = errors
        log("execution: " + json.dumps(errors))
        if cfg.render:
            out["pictures"] = _render(cfg, res, run_dir)
    path = run_dir / cfg.output
    arrays = {k: np.asarray(v) for k, v in out.items() if k not in ("errors", "pictures")}
    arrays["layout"] = np.array(json.dumps(model.layout.sizes))
    atomic_write(path, lambda tmp: np.savez(open(tmp, "wb"), **arrays))
    out["output"] = str(path)
    log(f"wrote {path}")
    return out


def _render(cfg, res, run_dir: Path) -> list[str]:
    from sim import render
    paths = []
    png, gif = run_dir / "inferred_final.png", run_dir / "inferred.gif"
    if len(res.arm_joints) == 0:   # nothing was executed (unreachable from the start)
        return paths
    render.render_png(cfg.scene, res, step=-1, path=png)
    paths.append(str(png))
    render.render_gif(cfg.scene, res, gif)
    paths.append(str(gif))
    return paths


@hydra.main(version_base="1.3", config_path="conf", config_name="infer")
def main(cfg: DictConfig) -> None:
    print(OmegaConf.to_yaml(cfg, resolve=True))
    try:
        infer(cfg)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
