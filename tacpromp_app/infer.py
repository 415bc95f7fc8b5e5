"""Infer the arm and hand motion for a desired tactile response with a trained checkpoint.

The desired response is the final tactile state of a demonstration: one of the scene's test
demos (default), of ``data.test_path`` / ``data.path``, or of any dataset (``target.dataset``).
Writes the posterior mean and variance of every channel to ``output`` (.npz) in the run
directory, by default ``infer-<checkpoint name>-<index>/`` next to the checkpoint; with
``execute`` runs the posterior mean in the simulation and reports ATRE (eq. 11) and the robot
RMSE (eq. 12); ``render`` adds pictures of the execution.

A context model (``tacpromp_context.ckpt`` of a moved-object experiment) is conditioned on the
object's pose too: ``target.object_pose=[x,y,yaw]`` (metres, radians, world frame; a model with
several context groups takes ``{group: [x,y,yaw]}``), by default the target demo's measured
placement; the execution puts the object there. ``target.start=demo`` takes the demo's
start state (arm pose and hand at step 0) as the evaluation's rows with the start do
(``eval.start_model``: the saved mean blended from it, or conditioned on it) and executes
from it. Under ``eval.posture_prior`` (the default) the execution's IK ends near the grasp
posture the checkpoint carries for the chosen component, as the evaluation's does.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig

from tacpromp_torch.checkpoint import atomic_write

from .config import (ConfigError, InferConfig, executor_options, grasp_branches, recorded_in,
                     scene_config, validate)
from .console import Console
from .datasets import check_user_datasets, dataset_path, read_demos
from .evaluation import (blend_start, blends_start, context_groups, demo_context,
                         posture_from_checkpoint, robot_truth, row_posterior, score_execution)
from .report import MEASURE_NAMES
from .train import read_checkpoint


def guard_text(info: dict) -> str:
    """What the transit guard (``extra["guard"]`` of ``sim.executor.execute``) found and did,
    in words for the console."""
    arm = ""
    if info.get("n_arm_hits"):
        if not info.get("arm_cleared"):
            how = "no other posture or turn cleared it: executed as inferred"
        elif info.get("turn_deg"):
            how = (f"the motion turned by {info['turn_deg']:+.0f} deg about the "
                   f"{info['pivot']}'s axis to clear it")
        else:
            how = (f"the IK ended near another demonstrated grasp posture (branch "
                   f"{info.get('posture')}) to clear it")
        arm = (f"; the arm came into an object at the approach or grasp ({info['n_arm_hits']} "
               f"checked steps): " + how)
    if not info.get("n_hits"):
        return "transit guard: the commanded transit keeps clear" + arm
    done = []
    if info.get("connect") is not None:
        done.append(f"the start bridged onto the motion's IK track at {info['connect']:.0%} of it")
    if info.get("late_rejected"):
        done.append(f"{info['late_rejected']} bridge(s) joining after the transit's end passed "
                    f"over (the robot in an object before they join)")
    if info.get("lift_m"):
        done.append(f"the transit lifted by {info['lift_m'] * 100:.0f} cm")
    what = (" and ".join(done) + " to clear it") if info.get("cleared") else \
        "nothing tried cleared it: executed as inferred"
    return (f"transit guard: {info['n_hits']} checked steps of the transit came too near an "
            f"object (or into the table, with eval.guard_static); {what}" + arm)


def infer_directory(cfg: DictConfig) -> Path:
    """``cfg.run_dir``, else ``infer-<checkpoint stem>-<target.index>`` beside the checkpoint."""
    if cfg.run_dir:
        return Path(cfg.run_dir)
    ckpt = Path(cfg.checkpoint)
    return ckpt.parent / f"infer-{ckpt.stem}-{cfg.target.index}"


def target_dataset(cfg: DictConfig) -> Path:
    """The dataset whose demo gives the desired response (see the module docstring)."""
    if cfg.target.dataset:
        return Path(cfg.target.dataset)
    return dataset_path(cfg, "test") or Path(cfg.data.path)


def infer(cfg: DictConfig) -> dict:
    """Returns {"mean", "variance" (T, D) numpy, "component", "component_probs", "errors"?,
    "pictures"?, "output": path}; prints a table of the results and the files written."""
    cfg = validate(cfg, InferConfig)
    torch.set_num_threads(cfg.threads)
    check_user_datasets(cfg)       # every input read before anything is written
    model, extra = read_checkpoint(Path(cfg.checkpoint))
    arm_kind = extra.get("arm", cfg.data.arm)
    source = target_dataset(cfg)
    ds, demos = read_demos(source, model.layout.sizes, arm_kind)
    i = cfg.target.index
    if not 0 <= i < len(demos):
        raise ConfigError(f"target.index={i} is out of range: {source} has {len(demos)} demos")
    if cfg.target.start not in ("demo", "none"):
        raise ConfigError(f"target.start must be 'demo' or 'none', got {cfg.target.start!r}")
    object_poses(cfg, model, ds.demos[i])      # checked before anything is written
    if cfg.execute or cfg.render:
        scene = scene_config(cfg)
        simulated = not (cfg.target.dataset or cfg.data.path or cfg.data.test_path)
        if not (simulated or recorded_in(source, scene)):
            raise ConfigError(f"execute=true runs the inferred motion in the simulated scene "
                              f"'{scene.name}', but the demos of {source} were not recorded in "
                              f"it: leave execute and render false to write the inferred "
                              f"trajectory only")
    run_dir = infer_directory(cfg)
    run_dir.mkdir(parents=True, exist_ok=True)
    with Console(run_dir / "infer.log", cfg.verbose, cfg.progress_bar) as con:
        return _infer(cfg, model, extra, arm_kind, source, ds, demos, run_dir, con)


def object_poses(cfg, model, demo) -> dict | None:
    """{context group: (3,) pose} to condition a context model on: ``target.object_pose``
    ([x, y, yaw] for a model with one context group, or {group: [x, y, yaw]}; groups not given:
    the target demo's measured ones), None for a model without context. Raises
    :class:`ConfigError` naming what does not fit."""
    from omegaconf import OmegaConf
    groups = context_groups(model)
    given = cfg.target.object_pose
    if given is not None and not isinstance(given, (list, tuple, dict)):
        given = OmegaConf.to_container(given, resolve=True)
    if not groups:
        if given is not None:
            raise ConfigError(f"target.object_pose={given}: the checkpoint's model has no "
                              f"context (fit one with model.context, e.g. +exp=hardness_moved, "
                              f"and use its tacpromp_context.ckpt)")
        return None
    if isinstance(given, (list, tuple)):
        if len(groups) != 1:
            raise ConfigError(f"target.object_pose: the model has {len(groups)} context groups "
                              f"({', '.join(groups)}): give {{group: [x, y, yaw]}}")
        given = {next(iter(groups)): given}
    given = dict(given or {})
    unknown = set(given) - set(groups)
    if unknown:
        raise ConfigError(f"target.object_pose: unknown context groups {sorted(unknown)}; the "
                          f"model's: {', '.join(groups)}")
    out = {}
    for g, size in groups.items():
        if g in given:
            v = np.asarray(given[g], dtype=float).reshape(-1)
            if v.shape != (size,) or not np.isfinite(v).all():
                raise ConfigError(f"target.object_pose.{g}: expected {size} finite numbers "
                                  f"[x m, y m, yaw rad], got {given[g]}")
            out[g] = torch.as_tensor(v, dtype=model.mean.dtype)
    missing = [g for g in groups if g not in out]
    if missing:
        try:
            recorded = demo_context(model, demo)
        except ValueError as e:
            raise ConfigError(f"target.object_pose: not given for {missing}, and {e}") from None
        out.update({g: recorded[g] for g in missing})
    return out


def _infer(cfg, model, extra: dict, arm_kind: str, source: Path, ds, demos, run_dir: Path,
           con: Console) -> dict:
    i = cfg.target.index
    tac, hand, arm = (model.layout.slices[g] for g in ("tactile", "hand", "arm"))
    s_star = demos[i][-1, tac].to(model.mean)
    context = object_poses(cfg, model, ds.demos[i])
    start = None
    if cfg.target.start == "demo":
        # raw units, resampled, the model's quaternion signs (a framed model's preprocess also
        # needs the placement; its first output stays in the world frame)
        ctx = None if context is None else {g: v[None] for g, v in context.items()}
        first = model.preprocess([demos[i]], context=ctx)[0][0, 0]
        start = (first[arm], first[hand])
    row = ("tacpromp_context" if context is not None else "tacpromp") + \
        ("_start" if start is not None else "")
    post = row_posterior(cfg, row, model, s_star, start, context)
    blended = start is not None and blends_start(cfg)
    # the motion: the posterior mean, or blended from the start (eval.start_model=blend)
    path = blend_start(post.mean, start, model.layout, arm_kind) if blended else post.mean
    out = {"mean": path.detach().cpu().numpy(), "variance": post.variance.cpu().numpy(),
           "component": int(post.component), "mahalanobis": float(post.mahalanobis),
           "extrapolating": bool(post.extrapolating),
           "component_probs": post.component_probs.cpu().numpy(),
           "desired_tactile_mN": s_star.cpu().numpy()}
    con.line(f"checkpoint {cfg.checkpoint}; desired tactile response: the final state of demo "
             f"{i} of {len(demos)} in {source}")
    if context is not None:
        out["object_pose"] = np.concatenate([c.cpu().numpy() for c in context.values()])
        con.line("object pose (x m, y m, yaw rad): " + "; ".join(
            f"{g} {np.round(c.cpu().numpy(), 4).tolist()}" for g, c in context.items()))
    if start is not None:
        con.line("start state: the demo's arm pose and hand at step 0"
                 + (", blended into the motion (eval.start_model=blend)" if blended else ""))
    if out["extrapolating"]:
        con.line(f"warning: the desired tactile response lies far outside the training data "
                 f"(Mahalanobis distance {out['mahalanobis']:.3g} under component "
                 f"{out['component']}, threshold {post.extrapolation_threshold:.3g}): the "
                 f"motion is an extrapolation of the model, not an inference")
    rows = [("most probable component (eq. 10)", str(out["component"]), ""),
            ("its probability p(d | s*)", f"{float(post.component_probs.max()):.3f}", ""),
            ("Mahalanobis distance of s* (threshold)",
             f"{out['mahalanobis']:.3g} ({post.extrapolation_threshold:.3g})", "")]
    if cfg.execute or cfg.render:
        from sim.executor import execute   # PyBullet is loaded only when something is executed
        scene = scene_config(cfg)
        from sim.placement import demo_placement
        record = ds.demos[i]
        # the objects where the demo had them, those given by target.object_pose there instead
        placement = demo_placement(record.arrays, scene) or {}
        if cfg.target.object_pose is not None:
            placement.update({g: c.cpu().numpy() for g, c in context.items()
                              if g in {o.name for o in scene.objects}})
        # the object the demo grasped (its touch is the target): holding another is a failure,
        # as in the evaluation
        label = int(record.label)                      # -1: no interaction recorded
        target = (scene.interactions[label].object
                  if 0 <= label < len(scene.interactions) else None)
        posture = None
        if cfg.eval.get("posture_prior"):
            # the grasp posture the evaluation's execution of this component ends near
            try:
                posture = posture_from_checkpoint(extra, int(post.component),
                                                  branches=grasp_branches(cfg))
            except ValueError as e:
                raise ConfigError(f"{cfg.checkpoint}: {e}") from None
            if posture is not None:
                con.line(f"grasp posture: the IK ends near component {int(post.component)}'s "
                         f"demonstrated one (eval.posture_prior, from the checkpoint)")
            else:
                con.line("note: eval.posture_prior is not applied here: the checkpoint carries "
                         "no grasp postures (written before 2026-12-22 #15, or its training "
                         "demos recorded no arm joints), so the IK ends near the rest posture or "
                         "on the start's own branch, as with eval.posture_prior=false")
        with con.stage("execute") as say:
            # the posterior mean; given the start, the executor blends from it (as blend_start)
            motion = post.mean.detach().cpu().numpy()
            res = execute(scene, motion[:, arm], motion[:, hand], arm_kind=arm_kind,
                          target=target,
                          sensor_noise=cfg.data.sensor_noise, seed=int(record.seed),
                          **executor_options(cfg), placement=placement or None,
                          start=((record.arrays["arm_joints"][0], record.arrays["hand"][0])
                                 if start is not None else None), posture=posture,
                          # controller=touch: the final closure towards the anticipated touch
                          touch_target=(out["mean"][-1, tac]
                                        if cfg.eval.controller == "touch" else None))
            truth = robot_truth(model, ds, arm_kind)[i]   # robot states against robot states
            errors = score_execution(arm_kind, truth, s_star, res, model.layout)
            errors["grasped"] = bool(res.grasped)
            slowed = res.extra.get("retimed", {}).get("executed_steps", len(res.arm_joints))
            how = res.extra.get("start_connect")      # eval.start_connect=nullspace
            if how is not None:
                say.append({"own": "the start on the motion's own IK track",
                            "fade": "the start on another IK branch: faded in"}.get(
                    how, f"the start joined the motion's IK track at step {how}"))
            if "guard" in res.extra:                  # eval.transit_guard
                say.append(guard_text(res.extra["guard"]))
            say.append(f"{len(res.arm_joints)} steps in simulation"
                       + (f", slowed to {slowed} by the joint speed limit "
                          f"({cfg.eval.max_joint_speed:g} rad/s)"
                          + (f" and acceleration limit ({cfg.eval.max_joint_accel:g} rad/s^2)"
                             if cfg.eval.get("max_joint_accel") is not None else "")
                          if slowed > len(res.arm_joints) else ""))
        if len(res.arm_joints):
            out["executed_tactile_mN"] = res.tactile
            out["executed_arm_joints"] = res.arm_joints
            out["executed_hand"] = res.hand
        out["errors"] = errors
        con.detail("execution: " + json.dumps(errors))
        rows += [(MEASURE_NAMES[m][0], f"{errors[m]:.3f}", MEASURE_NAMES[m][1])
                 for m in MEASURE_NAMES if m in errors]
        rows.append(("failure", errors["failure"] or "none", ""))
        if cfg.render:
            with con.stage("render") as say:
                from sim.placement import placed_scene
                out["pictures"] = pictures(placed_scene(scene, placement) if placement
                                           else scene, res, run_dir)
                say.append(f"{len(out['pictures'])} pictures")
    path = run_dir / cfg.output
    arrays = {k: np.asarray(v) for k, v in out.items() if k not in ("errors", "pictures")}
    arrays["layout"] = np.array(json.dumps(model.layout.sizes))
    atomic_write(path, lambda tmp: np.savez(open(tmp, "wb"), **arrays))
    out["output"] = str(path)
    con.line()
    con.line(f"{'measure':<44s}{'value':>10s}  unit")
    for what, value, unit in rows:
        con.line(f"{what:<44s}{value:>10s}  {unit}".rstrip())
    con.line()
    con.line(f"wrote: {path} (posterior mean and variance of every channel)")
    for picture in out.get("pictures", []):
        con.line(f"       {picture}")
    con.line(f"details: {con.log_path}")
    return out


def pictures(scene, res, run_dir: Path) -> list[str]:
    """inferred_final.png and inferred.gif of an execution in ``run_dir`` (none when nothing was
    executed: unreachable from the start)."""
    from sim import render
    if len(res.arm_joints) == 0:
        return []
    png, gif = run_dir / "inferred_final.png", run_dir / "inferred.gif"
    render.render_png(scene, res, step=-1, path=png)
    render.render_gif(scene, res, gif)
    return [str(png), str(gif)]
