"""The paper's evaluation protocol (section III): condition on a test demo's final tactile state,
pick the most probable component (eq. 10), execute the posterior mean in simulation (or score the
prediction itself), and compare with the test demonstration: robot RMSE of eq. (12), ATRE of
eq. (11), interaction recognition and failures.
"""
from __future__ import annotations

import copy
import multiprocessing as mp
import warnings

import numpy as np
import torch
from omegaconf import DictConfig

from sim.kinematics import forward_kinematics
from tacpromp_torch import ExtrapolationWarning, TacProMPMixture
from tacpromp_torch.metrics import atre, robot_rmse

from .config import executor_options, grasp_branches, scene_config
from .console import Console
from .datasets import sources

MEASURES = ("arm_position_cm", "arm_orientation", "arm_orientation_geodesic_rad", "hand_rad",
            "tactile_N", "tactile_sq_N2", "arm_position_cm_traj", "arm_orientation_traj",
            "arm_orientation_geodesic_rad_traj", "hand_rad_traj")
JOINT_MEASURES = ("arm_joints_rad", "arm_joints_rad_traj")     # data.arm=joints
# robot_rmse's keys -> (results key, factor to its unit)
ROBOT_MEASURES = {"hand": ("hand_rad", 1), "arm_position": ("arm_position_cm", 100),
                  "arm_orientation": ("arm_orientation", 1),
                  "arm_orientation_geodesic": ("arm_orientation_geodesic_rad", 1),
                  "arm_joints": ("arm_joints_rad", 1)}


def component_interactions(model: TacProMPMixture, demos, labels: torch.Tensor,
                           context=None) -> dict:
    """Which interaction each component stands for: the majority label of the training demos it
    is most responsible for (labels are used for this evaluation only, never for fitting)."""
    resp = (model.responsibilities(demos) if context is None
            else model.responsibilities(demos, context=context)).argmax(-1)
    return {int(c): int(torch.mode(labels[resp == c]).values) for c in resp.unique()}


def robot_errors(arm_kind: str, want: torch.Tensor, got: torch.Tensor, layout) -> dict:
    """Eq. (12) between a test demo (T, D) and the executed or predicted trajectories (T, D).

    Eq. (12) sums over t..t', the same limits as eq. (11), where they are the selected
    (conditioned) points: here the final step. Those are the plain keys; the ``*_traj`` keys are
    the same measures over the whole trajectory, whose first part (the transit from a random
    initial pose that touch says nothing about) weighs on both methods alike.

    With joint-angle arms (``arm_kind="joints"``) the joint RMSE (``arm_joints_rad``) and the
    paper's Cartesian measures of the flange, from pytorch-kinematics FK of both joint
    trajectories (the same keys as a pose arm's).
    """
    pairs = [(arm_kind, want, got)]
    if arm_kind == "joints":
        arm = layout.slices["arm"]
        poses = []
        for x in (want, got):
            p = x.detach().double().cpu().clone()
            p[:, arm] = forward_kinematics(p[:, arm])
            poses.append(p)
        pairs.append(("pose", *poses))
    out = {}
    for kind, a, b in pairs:
        for suffix, steps in (("", slice(-1, None)), ("_traj", slice(None))):
            for key, value in robot_rmse(a[steps], b[steps], layout.sizes, kind).items():
                name, factor = ROBOT_MEASURES[key]
                out[name + suffix] = factor * float(value)
    return out


def score_execution(arm_kind: str, want: torch.Tensor, s_star: torch.Tensor, res, layout) -> dict:
    """Errors of an executed motion against the demo it should reproduce: eq. (12) on the robot
    (arm pose from pytorch-kinematics FK of the executed joints), eq. (11) on the final tactile
    state (``tactile_N``: the norm in N; ``tactile_sq_N2``: squared as eq. (11) prints it, N^2),
    and the failure, if any (unreachable pose, object not held).

    A motion refused before its first step (its grasp end unreachable from the start) is scored
    by what the robot did: it stood at its home posture (``sim.robot.ARM_HOME``, hand open)
    for the whole trajectory and touched nothing (tactile response 0); ``executed_steps`` is 0.
    So every execution has every measure, and a failure cannot drop out of a mean.
    """
    failure = res.failure or (None if res.grasped else "object not grasped")
    hand, arm = layout.slices["hand"], layout.slices["arm"]
    steps = len(res.arm_joints)
    if steps == 0:                            # refused before the first step: never moved
        from sim.robot import ARM_HOME
        q = torch.as_tensor(ARM_HOME, dtype=torch.float64).expand(len(want), -1)
        hand_got = torch.zeros(len(want), hand.stop - hand.start, dtype=torch.float64)
        s_real = torch.zeros_like(s_star, dtype=torch.float64, device="cpu")
    else:
        q = torch.as_tensor(res.arm_joints, dtype=torch.float64)
        hand_got = torch.as_tensor(res.hand, dtype=torch.float64)
        s_real = torch.as_tensor(res.tactile[-1], dtype=torch.float64)
    executed = torch.zeros_like(want)
    executed[:, arm] = forward_kinematics(q) if arm_kind == "pose" else q
    executed[:, hand] = hand_got
    out = robot_errors(arm_kind, want, executed, layout)
    desired = s_star.double().cpu() / 1000                         # mN -> N
    out["tactile_N"] = float(atre(desired, s_real / 1000))
    out["tactile_sq_N2"] = float(atre(desired, s_real / 1000, squared=True))
    out["failure"] = failure
    out["executed_steps"] = steps
    # where a failure began: objects moved (first step), path stretches bridged, worst IK miss
    out["object_moved"] = res.extra.get("object_moved", {})
    out["bridged"] = [list(r) for r in res.extra.get("bridged", [])]
    # readings that are not touch (sim.tactile): [step, fingertip, force N, why], the first
    # three, and how many; reported, not a failure
    events = res.extra.get("touch_artefacts", [])
    out["touch_artefacts"] = {"count": len(events), "first": events[:3]}
    if "guard" in res.extra:                  # eval.transit_guard: what the guard found and did
        out["guard"] = res.extra["guard"]
    if "start_connect" in res.extra:          # eval.start_connect=nullspace: joined at, or fade
        out["start_connect"] = res.extra["start_connect"]
    if "retimed" in res.extra:                # eval.max_joint_speed/_accel: how many steps it took
        out["executed_steps_retimed"] = res.extra["retimed"]["executed_steps"]
    if "ik_error" in res.extra:
        finite = res.extra["ik_error"][np.isfinite(res.extra["ik_error"]).all(axis=1)]
        out["ik_miss_max"] = finite.max(axis=0).tolist() if len(finite) else None
    return out


def condition_final(model: TacProMPMixture, s_star: torch.Tensor, start=None, context=None,
                    start_chooses: bool = False, localisation: float | None = None):
    """The posterior given the final tactile state ``s_star`` (eq. 10 picks the component),
    and, where given, the robot's start state ``start`` = (arm (7,), hand (5,)) at step 0 and the
    measured ``context`` ({group: (size,)}). A target far outside the training data is flagged
    on the posterior (``extrapolating``, ``mahalanobis``) and reported by the caller, not as a
    Python warning.

    ``start_chooses`` (``eval.start_chooses``): False (default): the start state conditions the
    motion but takes no part in choosing the component: eq. (10) on the rest of what is
    observed (the touch, and the context groups the model's ``independent`` keeps in), as the
    scripted demonstrator draws the start without regard to the interaction; True: eq. (10) on
    everything observed, start included (the ``tacpromp_start`` row before 2026-12-22). Without
    a start state it changes nothing.

    ``localisation`` (``eval.localisation`` in the rows of ``eval.localised_rows``): the
    fitted model chooses the component as above, and :meth:`TacProMPMixture.localised` of that
    half-width conditions it (covariance localisation in phase: an observed start then shapes
    the transit, not the grasp); None: the model as fitted."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ExtrapolationWarning)
        if start is None and context is None and localisation is None:
            return model.condition({"tactile": s_star}, at=-1)
        obs, at = {"tactile": s_star}, {"tactile": -1}
        kw = {"context": context} if context is not None else {}
        if start is not None:
            obs.update(arm=start[0].to(s_star), hand=start[1].to(s_star))
            at.update(arm=0, hand=0)
            left_out = set(model.independent or ())
            if not start_chooses and not {"arm", "hand"} <= left_out:
                kept = [] if context is None else [g for g in context if g not in left_out]
                kw["select"] = ["tactile", *kept]
        post = model.condition(obs, at=at, **kw)
        if localisation is None:
            return post
        # the fitted model chose (as without localisation); the localised one conditions that
        return model.localised(localisation).condition(obs, at=at, component=post.component,
                                                       **kw)


# The rows of the results table: name -> (model, conditioned on the start state, on the context).
# promp and tacpromp are the paper's protocol (the final touch only).
ROWS = {"tacpromp": ("tacpromp", False, False), "promp": ("promp", False, False),
        "tacpromp_start": ("tacpromp", True, False),
        "tacpromp_context": ("tacpromp_context", False, True),
        "tacpromp_context_start": ("tacpromp_context", True, True)}
# The row each row with the start state is without it (eval.start_model=blend conditions as that).
WITHOUT_START = {"tacpromp_start": "tacpromp", "tacpromp_context_start": "tacpromp_context"}
# How the rows with the start state take it in (eval.start_model).
START_MODELS = ("condition", "blend")


def blends_start(cfg: DictConfig) -> bool:
    """Whether the rows with the start state blend from it (``eval.start_model=blend``) rather
    than condition on it; a replayed run's config.yaml from before the key: no."""
    return cfg.eval.get("start_model", "condition") == "blend"


def row_posterior(cfg: DictConfig, row: str, model: TacProMPMixture, s_star: torch.Tensor,
                  start=None, context=None):
    """The posterior of results row ``row`` (:data:`ROWS`) given the final touch ``s_star``, the
    robot's start state ``start`` (arm, hand) and the measured ``context``.

    ``eval.start_model=blend`` (the default since 2026-12-22 #12): the start conditions
    nothing; the posterior is that of the row without it (:data:`WITHOUT_START`, with that
    row's localisation) and the start enters as the executor connects every motion to where the
    robot stands (:func:`blend_start`). ``condition``: the start state conditions the model
    with the touch (:func:`condition_final`, with the row's localisation). A replayed run's
    config.yaml from before the key: condition (and, before ``eval.start_chooses``, the start
    choosing)."""
    if start is not None and blends_start(cfg):
        row, start = WITHOUT_START.get(row, row), None
    return condition_final(model, s_star, start, context,
                           bool(cfg.eval.get("start_chooses", True)), row_localisation(cfg, row))


def blend_start(mean: torch.Tensor, start, layout, arm_kind: str) -> torch.Tensor:
    """The motion ``mean`` (T, D) in raw units moved to begin at the robot's start state
    ``start`` = (arm (7,), hand (5,)) as the executor connects a motion to where the robot
    stands (``sim.blend``): the offset at step 0 fades out by minimum jerk over the first
    ``START_BLEND`` of the steps, for a pose arm as a translation and a rotation about one axis
    (``blend_from``), for joints and the hand joint by joint (without the executor's clip to
    the joint limits). What a row with ``eval.start_model=blend`` predicts; float64, CPU."""
    from sim.blend import START_BLEND, blend_from, start_fade   # the executor's own (no PyBullet)
    out = mean.detach().double().cpu().clone()
    arm, hand = layout.slices["arm"], layout.slices["hand"]
    a0, h0 = (torch.as_tensor(x).detach().double().cpu() for x in start)
    fade = torch.as_tensor(start_fade(len(out), START_BLEND))[:, None]
    if arm_kind == "pose":
        poses = out[:, arm].numpy().copy()
        poses[:, 3:] /= np.linalg.norm(poses[:, 3:], axis=1, keepdims=True)
        out[:, arm] = torch.as_tensor(blend_from(poses, a0.numpy(), START_BLEND))
    else:
        out[:, arm] += fade * (a0 - out[0, arm])
    out[:, hand] += fade * (h0 - out[0, hand])
    return out


def condition_job(cfg: DictConfig, scene, row: str, model: TacProMPMixture, demo: torch.Tensor,
                  record, truth: torch.Tensor):
    """What results row ``row`` does with one test demo: ``(s_star, post, job, path)``, its
    final touch (the target), the posterior (conditioned as the row says, :data:`ROWS`,
    :func:`row_posterior`), the keyword arguments of ``sim.executor.execute(scene, **job)``
    that execute the posterior mean there (None without a ``scene``: predictions scored,
    nothing executed) and the motion the row predicts (T, D): the posterior mean, or with
    ``eval.start_model=blend`` in a row with the start, that mean blended from the start
    (:func:`blend_start`; the executor, given the start, blends the same way).

    ``demo`` is the test demo (T, D) as the model reads it, ``record`` its dataset entry (label,
    seed, recorded arrays) and ``truth`` its resampled trajectory (T, D) in raw units, whose
    step 0 is the start state a row with the start conditions on. The execution happens where
    the test demo's objects stood (its recorded true placement); a row with the start, and every
    row of a scene whose objects move, starts the robot at the test demo's start joints.
    ``evaluate`` and ``scripts/replay_execution.py`` both build their executions here."""
    _, use_start, use_context = ROWS[row]
    layout = model.layout
    tac, hand, arm = (layout.slices[g] for g in ("tactile", "hand", "arm"))
    s_star = demo[-1, tac].to(model.mean)
    start = (truth[0, arm], truth[0, hand]) if use_start else None
    context = demo_context(model, record) if use_context else None
    post = row_posterior(cfg, row, model, s_star, start, context)
    path = post.mean
    if start is not None and blends_start(cfg):
        path = blend_start(post.mean, start, layout, cfg.data.arm)
    if scene is None:
        return s_star, post, None, path
    from sim.placement import demo_placement  # PyBullet: only when something is executed
    label = int(record.label)
    # the object the test demo grasped: holding another one is a failure
    target = scene.interactions[label].object if 0 <= label < len(scene.interactions) else None
    at_start = None
    # where the robot stood in the test demo; a demo without recorded joints starts at the
    # motion's own first state (as the paper's rows), its start being a pose
    if (use_start or scene.moved) and "arm_joints" in record.arrays:
        at_start = (record.arrays["arm_joints"][0], record.arrays["hand"][0])
    # given the start joints the executor blends from them; without (a demo that recorded its
    # start as a pose only) a blended row's motion itself begins there
    motion = post.mean if at_start is not None else path
    job = dict(arm=motion[:, arm].detach().cpu().numpy(),
               hand=motion[:, hand].detach().cpu().numpy(),
               arm_kind=cfg.data.arm, sensor_noise=cfg.data.sensor_noise,
               seed=int(record.seed), **executor_options(cfg),
               target=target, placement=demo_placement(record.arrays, scene),
               start=at_start,
               # controller=touch: the final closure towards the anticipated touch
               touch_target=(post.mean[-1, tac].detach().cpu().numpy()
                             if cfg.eval.controller == "touch" else None))
    return s_star, post, job, path


def row_localisation(cfg: DictConfig, row: str) -> float | None:
    """The localisation half-width results row ``row`` conditions with (``eval.localisation``
    if the row is in ``eval.localised_rows``), None for none; a replayed run's config.yaml from
    before the keys existed: None."""
    half = cfg.eval.get("localisation")
    return half if half is not None and row in (cfg.eval.get("localised_rows") or ()) else None


def context_groups(model) -> dict[str, int]:
    """{group: size} of a model's context ({} for a model without)."""
    spec = getattr(model, "context_spec", None)
    return dict(spec.sizes) if spec is not None else {}


def demo_context(model, demo) -> dict | None:
    """{group: (size,) tensor} of the measured context a demo recorded for ``model``'s context
    groups (arrays ``context_<group>``, :mod:`sim.placement`); None for a model without."""
    groups = context_groups(model)
    if not groups:
        return None
    from sim.placement import context_array
    out = {}
    for g in groups:
        name = context_array(g)
        if name not in demo.arrays:
            raise ValueError(f"the demo records no context array {name!r} for context group "
                             f"{g!r} (arrays: {sorted(demo.arrays)}): record the dataset with "
                             f"scene.placement set")
        out[g] = torch.as_tensor(np.asarray(demo.arrays[name])[0], dtype=model.mean.dtype)
    return out


def dataset_context(model, ds) -> dict | None:
    """{group: (N, size)} of the measured context of every demo of ``ds`` (see
    :func:`demo_context`)."""
    per = [demo_context(model, d) for d in ds.demos]
    if per[0] is None:
        return None
    return {g: torch.stack([c[g] for c in per]) for g in per[0]}


def robot_truth(model: TacProMPMixture, ds, arm_kind: str) -> torch.Tensor:
    """The robot states the demos of ``ds`` reached, resampled (n, T, D): where the demos record
    measured hand angles besides the hand commands the model learns, those."""
    hand = "hand_measured" if all("hand_measured" in d.arrays for d in ds.demos) else "hand"
    # a framed context model (arm_frame object / start_object) reads the placements too; its
    # first output stays in the world frame
    context = dataset_context(model, ds) if getattr(model, "_framed", False) else None
    return model.preprocess(ds.trajectories(dict(model.layout.sizes), sources(arm_kind, hand)),
                            context=context)[0]


def summarise(values: list[float]) -> list[float] | None:
    """[mean, 2 sigma] of ``values`` (None when there are none)."""
    if not values:
        return None
    t = torch.tensor(values, dtype=torch.float64)
    sd = float(t.std()) if len(values) > 1 else 0.0
    return [float(t.mean()), 2 * sd]


_SCENE = None      # per execution worker process: the scene


def _init_executor(scene, threads: int) -> None:
    global _SCENE
    torch.set_num_threads(threads)
    _SCENE = scene


def _execute_job(job: dict):
    from sim.executor import execute
    return execute(_SCENE, **job)


def grasp_postures(train_ds, branches: bool = False) -> dict:
    """``eval.posture_prior``: {interaction label: the medoid of the final arm joints (7,) of
    the training demos of that interaction, None: of all of them}: the demonstrated grasp
    posture an execution's IK should end near (``sim.executor.execute(posture=...)``). The
    medoid (the demo posture with the least summed distance to the others), not the mean: the
    demos of one interaction may end on more than one IK branch, and a mean of two branches is
    neither. None where the training demos (or any of them) recorded no arm joints: there is no
    demonstrated posture to go by.

    ``branches`` (``eval.guard_grasp``): each value is (k, 7) instead: the medoid, then one
    posture per other IK branch the demos ended on (:func:`posture_branches`), the executor's
    alternatives where the arm would meet an object at the grasp."""
    if train_ds is None or not train_ds.demos or not all("arm_joints" in d.arrays
                                                        for d in train_ds.demos):
        return None
    finals = np.stack([np.asarray(d.arrays["arm_joints"][-1], dtype=float)
                       for d in train_ds.demos])
    labels = np.array([int(d.label) for d in train_ds.demos])

    pick = posture_branches if branches else _medoid
    out = {None: pick(finals)}
    for lab in sorted(set(labels.tolist())):
        out[lab] = pick(finals[labels == lab])
    return out


def _medoid(q: np.ndarray) -> np.ndarray:
    """The row of ``q`` (n, 7) with the least summed max-joint distance to the others."""
    dist = np.abs(q[:, None, :] - q[None, :, :]).max(-1).sum(1)
    return q[int(np.argmin(dist))]


def posture_branches(q: np.ndarray, tol: float | None = None,
                     most: int | None = None) -> np.ndarray:
    """(k, 7): one representative posture per IK branch the postures ``q`` (n, 7) lie on, the
    medoid of all first (the posture of ``eval.posture_prior``), then the other branches' by
    how many of ``q`` they hold, at most ``most`` rows (default the executor's
    ``GRASP_POSTURES``). The branches: the medoid, then, of the postures farther than ``tol``
    [rad] on some joint from every one picked so far (default the executor's ``POSTURE_TOL``),
    their medoid, until none is left; each posture counts for the representative nearest it."""
    from sim.executor import GRASP_POSTURES, POSTURE_TOL
    tol = POSTURE_TOL if tol is None else tol
    most = GRASP_POSTURES if most is None else most
    q = np.asarray(q, dtype=float)
    left, picked = q, []
    while len(left):
        rep = _medoid(left)
        picked.append(rep)
        left = left[np.abs(left - rep).max(-1) > tol]
    reps = np.stack(picked)
    nearest = np.abs(q[:, None, :] - reps[None]).max(-1).argmin(1)
    count = np.bincount(nearest, minlength=len(reps))
    order = [0] + sorted(range(1, len(reps)), key=lambda k: (-count[k], k))
    return reps[order[:most]]


def posture_of(postures: dict, interaction) -> np.ndarray:
    """The grasp posture of :func:`grasp_postures` an execution of a component mapped to
    ``interaction`` ends near: that interaction's, or all demos' (ProMPs: None; a component
    mapped to no interaction: -1)."""
    return postures.get(interaction, postures[None])


def checkpoint_postures(model: TacProMPMixture, train_demos, train_labels, train_ds,
                        by_interaction: bool = True, context=None) -> dict | None:
    """The grasp postures a checkpoint carries for ``eval.posture_prior`` (``infer.py``
    executes with them, as the evaluation does): ``{"all": [7 joints], "by_component":
    {"c": [7 joints]}}``, each component's the posture of the interaction it maps to
    (:func:`component_interactions`, :func:`posture_of`: the evaluation's own rule);
    ``by_interaction=False`` (ProMPs) leaves ``by_component`` empty, every execution ends near
    ``all``. None where the training demos recorded no arm joints. ``"branches"`` holds the
    same with every posture a list of (k) postures (:func:`posture_branches`: the medoid, then
    the other IK branches' postures), for ``eval.guard_grasp``."""
    postures = grasp_postures(train_ds)
    if postures is None:
        return None
    branches = grasp_postures(train_ds, branches=True)
    out = {"all": [float(v) for v in postures[None]], "by_component": {},
           "branches": {"all": branches[None].tolist(), "by_component": {}}}
    if by_interaction:
        mapping = component_interactions(model, train_demos, train_labels, context)
        out["by_component"] = {str(c): [float(v) for v in posture_of(postures, mapping.get(c, -1))]
                               for c in range(model.n_components)}
        out["branches"]["by_component"] = {
            str(c): posture_of(branches, mapping.get(c, -1)).tolist()
            for c in range(model.n_components)}
    return out


def posture_from_checkpoint(extra: dict, component: int,
                            branches: bool = False) -> np.ndarray | None:
    """The grasp posture (7,) of :func:`checkpoint_postures` that an execution of ``component``
    ends near, None where the checkpoint carries none (written before 2026-12-22 #15, or its
    training demos recorded no arm joints). ``branches`` (``eval.guard_grasp``): (k, 7), the
    posture and the other branches' postures, where the checkpoint carries them (written since
    2026-12-25 #17; else the posture alone, (1, 7)). Raises ValueError naming what is
    malformed."""
    saved = extra.get("grasp_postures")
    if saved is None:
        return None
    if branches:
        q = posture_from_checkpoint(extra, component)
        got = saved.get("branches") if isinstance(saved, dict) else None
        if not isinstance(got, dict):
            return q[None]
        rows = np.asarray(got.get("by_component", {}).get(str(component), got.get("all")),
                          dtype=float)
        if rows.ndim != 2 or rows.shape[1] != 7 or not len(rows) or \
                not np.isfinite(rows).all():
            raise ValueError(f"the checkpoint's grasp posture branches of component "
                             f"{component} must be (k, 7) finite joint angles, got shape "
                             f"{rows.shape}")
        return rows
    if not isinstance(saved, dict) or "all" not in saved or \
            not isinstance(saved.get("by_component", {}), dict):
        raise ValueError("the checkpoint's grasp_postures must be {'all': [7 joints], "
                         "'by_component': {component: [7 joints]}}")
    q = np.asarray(saved.get("by_component", {}).get(str(component), saved["all"]), dtype=float)
    if q.shape != (7,) or not np.isfinite(q).all():
        raise ValueError(f"the checkpoint's grasp posture of component {component} must be 7 "
                         f"finite joint angles, got shape {q.shape}")
    return q


def same_job(a, b) -> bool:
    """Whether two execution jobs (or any of their values) are equal value for value: arrays
    and tensors element for element (a NaN never equals), dicts key for key, sequences item for
    item, anything else by ``==`` within the same type."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.dtype == b.dtype
                and a.shape == b.shape and bool(np.array_equal(a, b)))
    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        return (isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor)
                and a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b))
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same_job(a[k], b[k])
                                                                    for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(map(same_job, a, b))
    return type(a) is type(b) and bool(a == b)


def execute_all(scene, jobs: list[dict], workers: int = 1, threads: int = 1):
    """``sim.executor.execute(scene, **job)`` of every job, yielded in the order of ``jobs``:
    in this process (``workers=1``) or in ``workers`` processes (``threads`` torch threads
    each). Every execution builds its own world and draws from its own seed, so the results
    are the same whatever ``workers``, and a job equal to an earlier one (:func:`same_job`;
    e.g. a moved scene's ``tacpromp_context_start`` and ``tacpromp_context`` with
    ``eval.start_model=blend``) is executed once and its result copied."""
    first, by_seed = [], {}
    for j, job in enumerate(jobs):
        seen = by_seed.setdefault(job.get("seed"), [])
        match = next((u for u in seen if same_job(jobs[u], job)), None)
        if match is None:
            seen.append(j)
        first.append(j if match is None else match)
    unique = [j for j, f in enumerate(first) if f == j]
    copied = {f for j, f in enumerate(first) if f != j}
    kept, results = {}, _execute_each(scene, [jobs[u] for u in unique], workers, threads)
    for j, f in enumerate(first):
        if f == j:
            res = next(results)
            if j in copied:
                kept[j] = res
            yield res
        else:
            yield copy.deepcopy(kept[f])
    for _ in results:            # none left: lets the pool close
        pass


def _execute_each(scene, jobs: list[dict], workers: int, threads: int):
    """:func:`execute_all` of distinct jobs."""
    workers = max(1, min(int(workers), len(jobs)))
    if workers == 1:
        from sim.executor import execute  # PyBullet is loaded only when something is executed
        for job in jobs:
            yield execute(scene, **job)
        return
    method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
    if method == "fork":     # the IK's kinematic chain (~1 s to read) read once, here, for all
        from sim.kinematics import panda_chain
        panda_chain()
    with mp.get_context(method).Pool(workers, _init_executor, (scene, int(threads))) as pool:
        yield from pool.imap(_execute_job, jobs)


def evaluate(cfg: DictConfig, models: dict, train_demos, train_labels, test_ds, test_demos,
             console: Console, train_ds=None) -> dict:
    """The paper's protocol: condition on the final tactile state only, pick the most probable
    component, execute the posterior mean in simulation, compare with the test demonstration.
    Interaction recognition counts the test demos that carry a label (>= 0).

    Beside the paper's rows (``promp``, ``tacpromp``), over the same test demos, the same noise
    and the same executor: ``tacpromp_start`` (also conditioned on the robot's start state,
    the test demo's arm pose and hand at step 0) and, with a context model
    (``models["tacpromp_context"]``), ``tacpromp_context`` (touch + the measured object
    placement) and ``tacpromp_context_start`` (touch + placement + start state). Executions
    happen where the test demo's objects stood (its recorded true placement); a row
    conditioned on the start state, and every row of a scene whose objects move, starts the
    robot at the test demo's start state (``sim.executor.execute(start=...)``)."""
    layout = models["tacpromp"].layout
    scene = scene_config(cfg) if cfg.eval.execute else None
    rows_run = [r for r, (m, _, _) in ROWS.items() if m in models]
    if cfg.eval.get("rows"):                  # a subset, e.g. the context rows of a model option
        unknown = set(cfg.eval.rows) - set(rows_run)
        if unknown:
            raise ValueError(f"eval.rows: {sorted(unknown)} not available here (rows: "
                             f"{', '.join(rows_run)})")
        rows_run = [r for r in rows_run if r in cfg.eval.rows]
    contexts = {m: dataset_context(models[m], train_ds) if train_ds is not None else None
                for m in models}
    maps = {m: component_interactions(models[m], train_demos, train_labels, contexts.get(m))
            for m in models if m != "promp"}
    postures = None
    if cfg.eval.get("posture_prior") and scene is not None:
        postures = grasp_postures(train_ds, branches=grasp_branches(cfg))
        if postures is None:
            console.line("note: eval.posture_prior: the training demos recorded no arm joints, "
                         "so the executions end near the rest posture (as with "
                         "eval.posture_prior=false)")
    mapping = maps["tacpromp"]
    truth = models["tacpromp"].preprocess(test_demos)[0]          # (n, T, D) raw, resampled
    # An executed motion is compared with the robot states the test demo reached.
    measured = robot_truth(models["tacpromp"], test_ds, cfg.data.arm) if scene else truth
    table, per_demo = {}, []
    bar = console.bar(total=len(rows_run) * len(test_demos), unit="run",
                      desc="executing in simulation" if scene else "scoring predictions")
    # conditioning (in this process, in row and demo order), then the executions of every row
    # at once (independent, seeded: ``eval.workers`` processes give the same numbers as one)
    per_row, jobs = {}, []
    for name in rows_run:
        model_name = ROWS[name][0]
        model = models[model_name]
        per_row[name] = entries = []
        for i, demo in enumerate(test_demos):
            record = test_ds.demos[i]
            s_star, post, job, path = condition_job(cfg, scene, name, model, demo, record,
                                                    truth[i])
            label = int(record.label)
            interaction = (maps[model_name].get(int(post.component), -1)
                           if model_name != "promp" else None)
            row = {"demo": i, "label": label, "model": name,
                   "component": int(post.component), "interaction": interaction,
                   "mahalanobis": float(post.mahalanobis),
                   "extrapolating": bool(post.extrapolating)}
            entries.append((row, s_star))
            if postures is not None:   # the chosen interaction's demonstrated grasp posture
                job["posture"] = posture_of(postures, interaction)
            if scene is None:  # score the prediction itself against the test demo
                row.update(robot_errors(cfg.data.arm, truth[i], path.detach().double().cpu(),
                                        layout))
                row["failure"] = None
                continue
            jobs.append(job)
    results = iter(execute_all(scene, jobs, workers=int(cfg.eval.get("workers") or 1),
                               threads=int(cfg.get("threads") or 1)) if scene else ())
    for name in rows_run:
        model_name = ROWS[name][0]
        rows, failures, recognised = [], [], []
        for row, s_star in per_row[name]:
            i, interaction = row["demo"], row["interaction"]
            if interaction is not None and row["label"] >= 0:
                recognised.append(interaction == row["label"])
            if scene is not None:
                res = next(results)
                row.update(score_execution(cfg.data.arm, measured[i], s_star, res, layout))
            (failures if row["failure"] else rows).append(row)
            per_demo.append(row)
            bar.update()
            console.detail(
                f"  {name:9s} test demo {i}: interaction {row['label']} -> component "
                f"{row['component']}" + (f" ({interaction})" if interaction is not None else "")
                + (f", failure: {row['failure']}" if row.get("failure") else ""))
        measures = MEASURES + tuple(m for m in JOINT_MEASURES
                                    if any(m in r for r in rows + failures))
        entry = {m: summarise([r[m] for r in rows if m in r]) for m in measures}
        # the same over every execution, failed ones included (the paper's Table II ProMPs*)
        entry["all"] = {m: summarise([r[m] for r in rows + failures if m in r])
                        for m in measures}
        entry.update(failures=len(failures), n_test=len(test_demos),
                     extrapolating=sum(r["extrapolating"] for r in rows + failures),
                     not_moved=sum(r.get("executed_steps") == 0 for r in failures),
                     # executions with a reading that is not touch (reported, not a failure)
                     touch_artefacts=sum(bool(r.get("touch_artefacts", {}).get("count"))
                                         for r in rows + failures),
                     # executions the joint speed limit slowed (more steps than the motion)
                     slowed=sum(r.get("executed_steps_retimed", 0) > r.get("executed_steps", 0)
                                for r in rows + failures),
                     recognition_rate=(sum(recognised) / len(recognised)) if recognised else None)
        if any("start_connect" in r for r in rows + failures):
            # eval.start_connect=nullspace: executions whose start joined the motion's track in
            # the null space (the others began on it, or faded in from another branch)
            entry["start_connected"] = sum(isinstance(r.get("start_connect"), int)
                                           for r in rows + failures)
        table[name] = entry
    bar.close()
    return {"table": table, "per_demo": per_demo, "component_interactions": mapping,
            "scored": "executed in simulation" if scene else "predicted"}
