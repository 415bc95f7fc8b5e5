"""The experiment config: a typed schema of the application's own keys, checked in one place.

``conf/config.yaml`` (with ``conf/infer.yaml`` for inference) is composed by Hydra; :func:`validate`
merges it into the schema below, so a typo or a wrong type raises :class:`ConfigError` naming the
key (``seed: Value 'abc' of type 'str' could not be converted to Integer``). The groups that build
objects keep their own checks: ``scene`` is checked by :meth:`sim.config.SceneConfig.from_dict`,
``model`` by the model itself (:func:`build_model` names the key of a value it rejects),
``trainer`` / ``logger`` / ``callbacks`` by Lightning.
"""
from __future__ import annotations

import inspect
import json
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Optional

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.errors import InstantiationException
from omegaconf import MISSING, DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from sim.config import START_CONNECTS, SceneConfig
from tacpromp_torch import TacProMPMixture

ARM_KINDS = ("pose", "joints")


class ConfigError(ValueError):
    """A config value the experiment cannot run with; the message names the key."""


@dataclass
class DataConfig:
    root: str = "data"
    path: Optional[str] = None
    test_path: Optional[str] = None
    arm: str = "pose"
    demos_per_interaction: int = 20
    workers: int = 2
    sensor_noise: str = "default"
    batch_size: int = 64


# eval.loocv.rule: relative (within eval.loocv.tolerance of the best score) | one_se (within one
# standard error of it); tacpromp_app.train.choose_components
LOOCV_RULES = ("relative", "one_se")


@dataclass
class LOOCVConfig:
    enabled: bool = True
    max_components: int = 20
    tolerance: float = 0.02
    rule: str = "relative"             # relative (within tolerance of the best) | one_se
    method: str = "exact"
    n_init: int = 5                    # EM restarts per fold (at most model.n_init)
    workers: int = 2                   # LOOCV batches fitted at once (threads; same numbers)
    score: str = "grasp"               # what the auto rule compares: "grasp" (the robot at the
                                       # step conditioned on) or "trajectory" (the paper's RMSE
                                       # over the whole trajectory)


@dataclass
class EvalConfig:
    loocv: LOOCVConfig = field(default_factory=LOOCVConfig)
    controller: str = "position"
    transit_guard: bool = False        # lift an executed transit clear of the objects (every row)
    guard_static: bool = False         # ... and out of the table and the stands (with transit_guard)
    guard_bridges: bool = True         # ... and a faded start that hits: joint bridges tried first
    guard_grasp: bool = True           # ... and the arm's links clear at the approach and grasp
                                       # (other grasp postures, then turns; default since #18)
    guard_late_bridges: bool = True    # ... and a bridge joining after the transit's end kept
                                       # out of every object up to its join (hand too; #19)
    max_joint_speed: Optional[float] = 6.0    # rad/s: the arm never commanded faster (every row)
    max_joint_accel: Optional[float] = 25.0   # rad/s^2: nor accelerated faster (None: no limit)
    posture_prior: bool = True         # executions end near the chosen interaction's demo posture
    start_connect: str = "fade"          # from the robot's start into the motion: fade | nullspace
    start_chooses: bool = False          # the start state in eq. (10) (rows with the start)
    start_model: str = "blend"           # rows with the start: blend from it | condition on it
    localisation: Optional[float] = 0.3  # half-width of model.localised in localised_rows (None: none)
    localised_rows: list = field(default_factory=lambda: ["tacpromp_start", "tacpromp_context",
                                                          "tacpromp_context_start"])
    execute: Optional[bool] = None     # None: execute when the test demos are the scene's own
    figures: bool = True
    rows: Optional[list] = None        # rows of the results table to run (None: every one)
    workers: int = 2                   # execution processes (same numbers whatever the count)


@dataclass
class TrainConfig:
    seed: int = 0
    threads: int = 1
    progress_bar: bool = True
    verbose: bool = False
    experiment: Optional[str] = None   # None: the dataset's name (data.path), else the scene's
    run_dir: Optional[str] = None
    resume: bool = False
    data: DataConfig = field(default_factory=DataConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    scene: Dict[str, Any] = MISSING
    model: Dict[str, Any] = MISSING
    trainer: Dict[str, Any] = MISSING
    logger: Optional[Dict[str, Any]] = None
    callbacks: Dict[str, Any] = field(default_factory=dict)
    paper: Optional[Dict[str, Any]] = None


@dataclass
class TargetConfig:
    dataset: Optional[str] = None
    index: int = 0
    object_pose: Optional[Any] = None   # [x, y, yaw] or {object: [x, y, yaw]}; None: the demo's
    start: str = "none"                 # demo: from the demo's start state; none: not


@dataclass
class InferConfig(TrainConfig):
    checkpoint: str = MISSING
    target: TargetConfig = field(default_factory=TargetConfig)
    output: str = "inferred.npz"
    execute: bool = False
    render: bool = False


def validate(cfg: DictConfig, schema: type = TrainConfig) -> DictConfig:
    """``cfg`` typed by ``schema`` (every value resolved once, so interpolations are checked too),
    after the checks of the values the schema's types cannot express."""
    try:
        typed = OmegaConf.merge(OmegaConf.structured(schema), cfg)
        OmegaConf.to_container(typed, resolve=True, throw_on_missing=True)
    except OmegaConfBaseException as e:
        raise ConfigError(f"{e.full_key}: {str(e).splitlines()[0]}") from None
    for key, value in (("threads", typed.threads), ("data.workers", typed.data.workers),
                       ("eval.workers", typed.eval.workers),
                       ("eval.loocv.workers", typed.eval.loocv.workers),
                       ("eval.loocv.n_init", typed.eval.loocv.n_init),
                       ("data.batch_size", typed.data.batch_size),
                       ("data.demos_per_interaction", typed.data.demos_per_interaction)):
        if value < 1:
            raise ConfigError(f"{key} must be an int >= 1, got {value}")
    if typed.data.arm not in ARM_KINDS:
        raise ConfigError(f"data.arm must be 'pose' or 'joints', got {typed.data.arm!r}")
    if typed.eval.loocv.max_components < 1:
        raise ConfigError(f"eval.loocv.max_components must be an int >= 1, got "
                          f"{typed.eval.loocv.max_components}")
    if not 0 <= typed.eval.loocv.tolerance < 1:
        raise ConfigError(f"eval.loocv.tolerance must be in [0, 1), got {typed.eval.loocv.tolerance}")
    if typed.eval.loocv.rule not in LOOCV_RULES:
        raise ConfigError(f"eval.loocv.rule must be {' or '.join(LOOCV_RULES)}, got "
                          f"{typed.eval.loocv.rule!r}")
    from tacpromp_torch.selection import SCORES
    if typed.eval.loocv.score not in SCORES:
        raise ConfigError(f"eval.loocv.score must be one of {', '.join(SCORES)}, got "
                          f"{typed.eval.loocv.score!r}")
    if typed.eval.localisation is not None:
        from tacpromp_torch.localisation import check_half_width
        try:
            check_half_width(typed.eval.localisation)
        except ValueError as e:
            raise ConfigError(f"eval.localisation must be null or a positive half-width: "
                              f"{e}") from None
    from .evaluation import ROWS, START_MODELS
    unknown = sorted(set(typed.eval.localised_rows) - set(ROWS))
    if unknown:
        raise ConfigError(f"eval.localised_rows names unknown rows {unknown}; rows: "
                          f"{', '.join(ROWS)}")
    if typed.eval.start_model not in START_MODELS:
        raise ConfigError(f"eval.start_model must be one of {', '.join(START_MODELS)}, got "
                          f"{typed.eval.start_model!r}")
    if typed.eval.start_connect not in START_CONNECTS:
        raise ConfigError(f"eval.start_connect must be one of {', '.join(START_CONNECTS)}, got "
                          f"{typed.eval.start_connect!r}")
    scene = scene_config(typed)
    if typed.experiment is None:
        typed.experiment = Path(typed.data.path).name if typed.data.path else typed.scene.name
    if typed.data.path or typed.data.test_path:
        typed.paper = None              # the paper's numbers belong to the paper's datasets
    typed.eval.execute = execution(typed, scene)
    n = typed.model.n_components
    build_model(typed, 1 if n == "auto" else n)     # the model checks its own arguments
    if typed.model.get("context"):
        build_model(typed, 1 if n == "auto" else n, context=True)
    for key, callback in typed.callbacks.items():   # so do the callbacks
        try:
            hydra.utils.instantiate(callback)
        except InstantiationException as e:
            cause = e.__cause__ if e.__cause__ is not None else e
            raise ConfigError(f"callbacks.{key}: {str(cause).splitlines()[0]}") from None
    return typed


def recorded_in(path: str | Path, scene: SceneConfig) -> bool:
    """Whether the dataset at ``path`` was recorded in the simulated ``scene`` (its meta.json
    names the scene config it was simulated with)."""
    meta = Path(path) / "meta.json"
    try:
        recorded = json.loads(meta.read_text()).get("info", {}).get("scene_config")
        return recorded is not None and SceneConfig.from_dict(recorded) == scene
    except (OSError, ValueError, AttributeError):
        return False


def execution(cfg: DictConfig, scene: SceneConfig) -> bool:
    """``eval.execute`` resolved, before any work: unset, the inferred motions are executed when
    the test demos are the scene's own (its simulated test split, or a ``data.test_path``
    recorded in it) and the predictions are scored otherwise; ``true`` without such test demos
    raises :class:`ConfigError` saying what to do instead."""
    asked = cfg.eval.execute
    if not (cfg.data.path or cfg.data.test_path):
        return True if asked is None else asked
    own = bool(cfg.data.test_path) and recorded_in(cfg.data.test_path, scene)
    if asked is None:
        return own
    if own or not asked:
        return asked
    if not cfg.data.test_path:
        raise ConfigError(
            "eval.execute=true, but data.path has no test demonstrations to execute: give them "
            "with data.test_path=DIR and eval.execute=false (the predicted trajectories are "
            "scored against them), or leave eval.execute unset (LOOCV only); executing needs "
            f"test demos recorded in the simulated scene '{scene.name}'")
    raise ConfigError(
        f"eval.execute=true executes the inferred motions in the simulated scene '{scene.name}', "
        f"but the demos of data.test_path={cfg.data.test_path} were not recorded in it: pass "
        "eval.execute=false to score the predicted trajectories against them")


def scene_config(cfg: DictConfig) -> SceneConfig:
    """The typed scene of the simulated world (its errors name the key: ``scene.hand.max_torque``)."""
    try:
        return SceneConfig.from_dict(OmegaConf.to_container(cfg.scene, resolve=True))
    except ValueError as e:
        raise ConfigError(str(e)) from None


# the keys of the context model (the tacpromp_context rows); the paper's models get none of them
CONTEXT_KEYS = ("context", "context_noise", "arm_frame", "frame_context", "shared_marginal",
                "independent")


def context_noise(cfg: DictConfig) -> dict:
    """Per context group the measurement variance of the motion capture (``scene.mocap``):
    (3,) [m^2, m^2, rad^2] of (x, y, yaw), unless ``model.context_noise`` gives it."""
    import math
    given = cfg.model.get("context_noise")
    if given is not None:
        return OmegaConf.to_container(given, resolve=True)
    mocap = scene_config(cfg).mocap
    var = [mocap.position ** 2, mocap.position ** 2, math.radians(mocap.yaw_deg) ** 2]
    return {g: var for g in cfg.model.context}


def model_kwargs(cfg: DictConfig, context: bool = False) -> dict:
    """The model's keyword arguments: ``cfg.model`` but ``_target_`` and ``n_components``;
    joint-angle arm data carries no quaternion (``orientation=None``). ``context``: those of the
    context model (``model.context`` groups, their noise, ``model.arm_frame``); else the keys
    of :data:`CONTEXT_KEYS` are left out."""
    kw = OmegaConf.to_container(cfg.model, resolve=True)
    kw.pop("_target_")
    kw.pop("n_components")
    for key in CONTEXT_KEYS:
        kw.pop(key, None)
    if context:
        kw["context"] = dict(cfg.model.context)
        kw["context_noise"] = context_noise(cfg)
        frame = cfg.model.get("arm_frame") or "world"
        kw["arm_frame"] = frame
        if frame != "world" and cfg.model.get("frame_context") is not None:
            fc = cfg.model.frame_context
            kw["frame_context"] = fc if isinstance(fc, str) else list(fc)
        for key in ("shared_marginal", "independent"):
            if cfg.model.get(key) is not None:
                kw[key] = list(cfg.model[key])
    if cfg.data.arm == "joints":
        kw["orientation"] = None
    return kw


def grasp_branches(cfg: DictConfig) -> bool:
    """Whether executions get the demos' other grasp-posture branches beside the posture
    (``eval.guard_grasp``, which acts only with ``eval.transit_guard``): else the posture alone,
    (7,), as before the grasp guard."""
    return bool(cfg.eval.get("guard_grasp")) and bool(cfg.eval.get("transit_guard"))


def executor_options(cfg: DictConfig) -> dict:
    """The ``sim.executor.execute`` options every execution of a run shares, from ``eval``:
    controller, transit guard, joint speed limit, start connection (the same for every row)."""
    return dict(controller=cfg.eval.controller, guard=bool(cfg.eval.get("transit_guard")),
                guard_static=bool(cfg.eval.get("guard_static")),
                guard_bridges=bool(cfg.eval.get("guard_bridges")),
                guard_grasp=bool(cfg.eval.get("guard_grasp")),
                guard_late_bridges=bool(cfg.eval.get("guard_late_bridges")),
                max_joint_speed=cfg.eval.get("max_joint_speed"),
                max_joint_accel=cfg.eval.get("max_joint_accel"),
                start_connect=cfg.eval.get("start_connect") or "fade")


def build_model(cfg: DictConfig, n_components, context: bool = False) -> TacProMPMixture:
    """``cfg.model`` instantiated with ``n_components`` (``context``: the context model); a
    value the model rejects raises :class:`ConfigError` naming its key under ``model.``."""
    try:
        return hydra.utils.instantiate({"_target_": cfg.model._target_,
                                        **model_kwargs(cfg, context)},
                                       n_components=n_components, _convert_="all")
    except InstantiationException as e:
        unknown = re.search(r"unexpected keyword argument '(\w+)'", str(e))
        if unknown:
            known = sorted(set(inspect.signature(hydra.utils.get_class(cfg.model._target_))
                               .parameters) - {"kwargs", "n_components"})
            raise ConfigError(f"model.{unknown.group(1)}: not a key of the model (its keys: "
                              f"{', '.join(known)})") from None
        cause = e.__cause__ if isinstance(e.__cause__, ValueError) else e
        msg = str(cause).splitlines()[0]
        raise ConfigError(f"model.{msg}" if msg.split()[0] in cfg.model else f"model: {msg}") \
            from None


def run_directory(cfg: DictConfig) -> Path:
    """``cfg.run_dir``, else Hydra's run directory, else ``outputs/DATE/TIME`` (outside Hydra)."""
    if cfg.run_dir:
        return Path(cfg.run_dir)
    if HydraConfig.initialized():
        return Path(HydraConfig.get().runtime.output_dir)
    return Path("outputs") / time.strftime("%Y-%m-%d/%H-%M-%S")


# What a fitted model depends on: resuming a run with another value of any of these would mix
# two experiments (the data keys make the demonstrations, eval.loocv chooses n_components).
CHECKPOINT_KEYS = ("seed", "scene", "model", "data.path", "data.arm", "data.demos_per_interaction",
                   "data.sensor_noise", "data.batch_size", "eval.loocv", "trainer")
NOT_CHECKPOINT_KEYS = ("trainer.enable_progress_bar",)


def _flatten(value, prefix: str, out: dict) -> dict:
    if isinstance(value, dict):
        for k, v in value.items():
            _flatten(v, f"{prefix}.{k}" if prefix else str(k), out)
    else:
        out[prefix] = value
    return out


def checkpoint_config(cfg) -> dict:
    """The resolved values a fitted model depends on (:data:`CHECKPOINT_KEYS`), as a flat
    ``{"model.num_basis": 50, ...}`` dict of plain values; ``cfg`` a DictConfig or plain dict."""
    plain = OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else cfg
    flat = _flatten(plain, "", {})
    return {k: v for k, v in flat.items()
            if any(k == key or k.startswith(key + ".") for key in CHECKPOINT_KEYS)
            and k not in NOT_CHECKPOINT_KEYS}


def config_differences(old: dict, new: dict) -> list[str]:
    """``key (old -> new)`` for every key whose value differs between two
    :func:`checkpoint_config` dicts (a key only in one: ``unset``)."""
    out = []
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key, "unset"), new.get(key, "unset")
        if a != b:
            out.append(f"{key} ({a!r} -> {b!r})")
    return out
