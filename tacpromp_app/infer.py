"""Infer the arm and hand motion for a desired tactile response with a trained checkpoint.

The desired response is the final tactile state of a demonstration: one of the scene's test
demos (default) or of any dataset (``target.dataset``). Writes the posterior mean and variance of
every channel to ``output`` (.npz); with ``execute`` runs the posterior mean in the simulation and
reports ATRE (eq. 11) and the robot RMSE (eq. 12); ``render`` adds pictures of the execution.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig

from sim import render
from sim.executor import execute
from tacpromp_torch import load_dataset
from tacpromp_torch.checkpoint import atomic_write, load_checkpoint

from .config import InferConfig, run_directory, scene_config, validate
from .datasets import dataset_path, sources
from .evaluation import robot_truth, score_execution


def infer(cfg: DictConfig, log=print) -> dict:
    """Returns {"mean", "variance" (T, D) numpy, "component", "component_probs", "errors"?,
    "output": path}."""
    cfg = validate(cfg, InferConfig)
    torch.set_num_threads(cfg.threads)
    model, extra = load_checkpoint(cfg.checkpoint)
    arm_kind = extra.get("arm", cfg.data.arm)
    run_dir = run_directory(cfg)
    run_dir.mkdir(parents=True, exist_ok=True)
    ds = load_dataset(cfg.target.dataset or dataset_path(cfg, "test"))
    demos = ds.trajectories(dict(model.layout.sizes), sources(arm_kind))
    i = cfg.target.index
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
        scene = scene_config(cfg)
        res = execute(scene, out["mean"][:, arm], out["mean"][:, hand], arm_kind=arm_kind,
                      sensor_noise=cfg.data.sensor_noise, seed=int(ds.demos[i].seed),
                      controller=cfg.eval.controller)
        truth = robot_truth(model, ds, arm_kind)[i]   # robot states against robot states
        errors = score_execution(arm_kind, truth, s_star, res, model.layout)
        errors["grasped"] = bool(res.grasped)
        if len(res.arm_joints):
            out["executed_tactile_mN"] = res.tactile
            out["executed_arm_joints"] = res.arm_joints
            out["executed_hand"] = res.hand
        out["errors"] = errors
        log("execution: " + json.dumps(errors))
        if cfg.render:
            out["pictures"] = pictures(scene, res, run_dir)
    path = run_dir / cfg.output
    arrays = {k: np.asarray(v) for k, v in out.items() if k not in ("errors", "pictures")}
    arrays["layout"] = np.array(json.dumps(model.layout.sizes))
    atomic_write(path, lambda tmp: np.savez(open(tmp, "wb"), **arrays))
    out["output"] = str(path)
    log(f"wrote {path}")
    return out


def pictures(scene, res, run_dir: Path) -> list[str]:
    """inferred_final.png and inferred.gif of an execution in ``run_dir`` (none when nothing was
    executed: unreachable from the start)."""
    if len(res.arm_joints) == 0:
        return []
    png, gif = run_dir / "inferred_final.png", run_dir / "inferred.gif"
    render.render_png(scene, res, step=-1, path=png)
    render.render_gif(scene, res, gif)
    return [str(png), str(gif)]
