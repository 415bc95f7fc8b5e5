"""Model selection: leave-one-out cross-validation RMSE against the number of components
(paper section III-A.2, Figs. 5 and 8)."""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Iterable, Mapping

import torch
from torch import Tensor

from .conditioning import MixtureConditioning, ObservationModel
from .basis import resample
from .em import GMM, EMSettings, EMState, e_step, sufficient_stats
from .mixture import FitData, TacProMPMixture, WeightSpan, as_demo_list


@dataclass
class LOOCVResult:
    """Per candidate: RMSE of every held-out demo (N,), its predicted trajectory (N, T, D) in
    raw units, and the component it was assigned to (N,); ``robot`` the scored channels and
    ``at`` the step conditioned on."""

    errors: dict[int, Tensor]
    predictions: dict[int, Tensor]
    components: dict[int, Tensor]
    ground_truth: Tensor
    robot: list[int] | None = None
    at: int = -1

    def grasp_errors(self) -> dict[int, Tensor]:
        """Per candidate (N,): the error of the predicted robot state (hand and arm, raw units)
        at the step conditioned on, ||q_pred(at) - q_true(at)||: where the touch is, the grasp."""
        if self.robot is None:
            raise ValueError("this LOOCVResult does not name its robot channels")
        truth = self.ground_truth[:, self.at, self.robot]
        return {n: (p[:, self.at, self.robot] - truth).norm(dim=-1)
                for n, p in self.predictions.items()}

    def summary(self, score: str = "trajectory") -> dict[int, tuple[float, float]]:
        """{n: (mean, std)} over the held-out demos of ``score``: ``"trajectory"`` (the paper's
        LOOCV RMSE over every step) or ``"grasp"`` (:meth:`grasp_errors`)."""
        if score not in SCORES:
            raise ValueError(f"score must be one of {SCORES}, got {score!r}")
        errors = self.errors if score == "trajectory" else self.grasp_errors()
        return {n: (float(e.mean()), float(e.std())) for n, e in errors.items()}


METHODS = ("exact", "warm", "update")
SCORES = ("trajectory", "grasp")
BUDGET = 1 << 22   # largest batch of component covariances (fits x D x r x r) per EM chunk


def loocv(demos, n_components: Iterable[int], layout: Mapping[str, int] | None = None,
          noise: Mapping[str, float] | None = None, condition_on: str = "tactile",
          at: int = -1, progress: bool = False, method: str = "exact",
          fold_chunk: int | None = None, workers: int = 1, **model_kwargs) -> LOOCVResult:
    """Leave each demo out in turn, fit on the rest, condition on the held-out demo's
    ``condition_on`` group at step ``at``, pick the most probable component (eq. 10) and score the
    predicted trajectory of every other group (hand and arm: the robot) against the held-out
    demo, as sqrt(mean_t ||q_pred - q_true||^2) in raw units.

    ``method="exact"`` (default) is a true leave-one-out: fold i is exactly
    ``TacProMPMixture(n, layout, noise, **model_kwargs).fit(demos without i)`` (same seed) then
    ``condition`` on demo i: the fold's quaternion reference, min-max scaler (eq. 13), weight
    span, restart features, k-means++ restarts and EM see only its N - 1 demos, so the held-out
    demo influences nothing but its own conditioning target. The folds are independent problems
    and run as one batch of EM fits (``fold_chunk`` folds at a time; default: as many as keep the
    covariances below ``BUDGET`` elements); folds whose spans differ in rank run in separate
    batches. Equal to separate fits to rounding (tested at 1e-8). ``workers > 1`` runs that many
    batches at once in threads, the batches of every candidate queued together (torch releases
    the GIL in its kernels; each batch is the same computation as with one worker, so the result
    is the same bit for bit).

    Two faster approximations reuse the full-data fit, so the held-out demo shapes its own
    fold's model (its scaler, span, quaternion reference and, through the starting point or the
    statistics, the partition). Use them only for a quick look:

    - ``"warm"``: EM per fold on the other demos, started from the full-data fit's
      responsibilities.
    - ``"update"``: the full-data fit's sufficient statistics minus the held-out demo's share and
      one M-step (the others' responsibilities are not re-estimated); exact for one component.

    Measured against ``"exact"`` with ``scripts/bench_loocv.py --methods exact,update,warm
    --seeds 0,1,2 --compare`` (``synthetic.multimodal_demos(20, 3, seed)``: N = 60, K = 50,
    T = 200, n = 1..20): ``"update"`` and ``"warm"`` gave identical RMSEs there (the warm start
    sits at its fixed point). Equal to exact at n = 1 and n = 3; 21-28 % *below* exact at n = 2
    (the held-out demo helps place its own mode); between -5 % and +6 % for n = 4..20. The
    2 %-rule (smallest n within 2 % of the best) picks n = 2 with either approximation and n = 3
    with ``"exact"`` on all three seeds. Time (1 thread, CPU seconds, under other jobs): exact
    11-13 s (``docs/benchmarks.md``), warm 2.5-3.6 s, update 1.3-1.4 s.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if not isinstance(workers, int) or isinstance(workers, bool) or workers < 1:
        raise ValueError(f"workers must be a positive int, got {workers!r}")
    if method != "exact":
        return _approximate_loocv(demos, n_components, layout, noise, condition_on, at,
                                  progress, method, fold_chunk or 32, **model_kwargs)
    template = TacProMPMixture(1, layout, noise, **model_kwargs)
    demos = as_demo_list(demos, template.num_channels)
    traj = resample([d.to(torch.float64) for d in demos], template.num_steps)
    n = traj.shape[0]
    if n < 3:
        raise ValueError(f"leave-one-out needs at least 3 demonstrations, got {n}")
    candidates = list(n_components)
    for k in candidates:
        if not isinstance(k, int) or isinstance(k, bool) or not 1 <= k <= n - 1:
            raise ValueError(f"{k!r} components cannot be fit on {n - 1} demos per fold: "
                             f"n_components must be ints in 1 .. {n - 1}")
    folds = _prepare_folds(template, traj)
    channels = template.layout.channels(condition_on)
    robot = [c for g in template.layout.sizes if g != condition_on
             for c in template.layout.channels(g)]
    truth = torch.stack([f.held_out for f in folds])                       # (N, T, D)
    obs, _, _ = template.observation({condition_on: truth[0, at, channels]}, at)
    ch = obs.channels
    offset = torch.stack([f.offset for f in folds])                        # (N, D)
    scale = torch.stack([f.scale for f in folds])
    y = (truth[:, at, channels] - offset[:, ch]) / scale[:, ch]            # (N, m)
    groups: dict[int, list[int]] = {}
    for i, f in enumerate(folds):
        groups.setdefault(f.data.span.z.shape[1], []).append(i)
    it = candidates
    if progress:
        from tqdm.auto import tqdm
        it = tqdm(candidates, desc="LOOCV", unit="candidate")
    n_restarts = 1 if template.init == "weights" else 2

    def batches(k: int) -> list[list[int]]:
        """The folds of candidate k in batches: one rank group at a time, ``chunk`` folds."""
        out = []
        for r, members in groups.items():
            per_fold = max(1, (1 if k == 1 else n_restarts * template.n_init) * k * r * r)
            chunk = fold_chunk or max(1, BUDGET // per_fold)
            out += [members[lo:lo + chunk] for lo in range(0, len(members), chunk)]
        return out

    def predict(k: int, idx: list[int]) -> tuple[Tensor, Tensor]:
        """Fit the folds ``idx`` with k components in one batch and predict their held-out
        demos: trajectories (F, T, D) in raw units and the chosen components (F,)."""
        sel = torch.tensor(idx, device=truth.device)
        spans = [folds[i].data.span for i in idx]
        feats = [folds[i].data.features for i in idx]
        z = torch.stack([sp.z for sp in spans])
        gmm = EMState(template.em_settings(k)).start(
            z, None, n_init=template.n_init, seed=template.seed,
            features=None if feats[0] is None else torch.stack(feats)).run().result()
        factor = torch.stack([sp.factor for sp in spans])                # (F, P, r)
        means = torch.stack([sp.mu0 for sp in spans])[:, None] + \
            gmm.means @ factor.transpose(-1, -2)                         # (F, k, P)
        cm = MixtureConditioning(means, gmm.covs, gmm.log_weights, factor,
                                 torch.stack([sp.sigma2 for sp in spans]), obs, y[sel])
        w = cm.weights_mean()
        return (template.to_raw(template.mean_trajectory(w), offset=offset[sel, None],
                                scale=scale[sel, None]), cm.component)

    pool = ThreadPoolExecutor(workers) if workers > 1 else None
    try:
        errors, preds, comps = {}, {}, {}
        # with workers, the batches of every candidate are queued at once (a candidate often is
        # one batch: its folds fit in one), so that the candidates' batches run side by side
        queued = {k: [pool.submit(predict, k, idx) for idx in batches(k)]
                  for k in candidates} if pool else {}
        for k in it:
            jobs = batches(k)
            run = (f.result() for f in queued[k]) if pool else \
                (predict(k, idx) for idx in jobs)
            traj_k = truth.new_empty(truth.shape)
            comp_k = torch.empty(n, dtype=torch.long, device=truth.device)
            for idx, (traj, comp) in zip(jobs, run):
                traj_k[idx], comp_k[idx] = traj, comp
            errors[k] = ((traj_k[..., robot] - truth[..., robot]) ** 2).sum(-1).mean(-1).sqrt()
            preds[k], comps[k] = traj_k, comp_k
    finally:
        if pool is not None:
            pool.shutdown()
    return LOOCVResult(errors, preds, comps, truth, robot, at)


@dataclass
class Fold:
    """One fold of a true leave-one-out: what its fit needs and its held-out demo."""

    data: FitData          # prepared on the N - 1 demos of the fold only
    held_out: Tensor       # (T, D) raw units, quaternion signs by the fold's reference
    offset: Tensor         # (D,) the fold's min-max scaler (eq. 13)
    scale: Tensor


def _prepare_folds(template: TacProMPMixture, traj: Tensor) -> list[Fold]:
    """Prepare every fold from its own demos (``prepare_fit``), then bring its held-out demo into
    the fold's quaternion signs (``preprocess`` with the fold's reference)."""
    n = traj.shape[0]
    folds = []
    for i in range(n):
        keep = torch.cat([torch.arange(i, device=traj.device),
                          torch.arange(i + 1, n, device=traj.device)])
        data = template.prepare_fit(traj[keep])
        held, _ = template.preprocess(traj[i:i + 1])
        folds.append(Fold(data, held[0], template.offset.clone(), template.scale.clone()))
    return folds


def _approximate_loocv(demos, n_components: Iterable[int], layout, noise, condition_on: str,
                       at: int, progress: bool, method: str, fold_chunk: int,
                       **model_kwargs) -> LOOCVResult:
    """``method="warm"`` or ``"update"`` of :func:`loocv`: folds share the full-data scaler,
    span and quaternion reference."""
    template = TacProMPMixture(1, layout, noise, **model_kwargs)
    data = template.prepare_fit(demos)
    raw, z0 = data.raw, data.span.z                                      # z0 (N, r)
    n = raw.shape[0]
    target = raw[:, at, template.layout.channels(condition_on)]            # (N, c)
    obs, y, _ = template.observation({condition_on: target}, at)
    robot = [c for g in template.layout.sizes if g != condition_on
             for c in template.layout.channels(g)]
    eye = torch.eye(n, dtype=torch.bool, device=z0.device)
    candidates = list(n_components)
    it = candidates
    if progress:
        from tqdm.auto import tqdm
        it = tqdm(candidates, desc="LOOCV", unit="candidate")
    errors, preds, comps = {}, {}, {}
    for k in it:
        if k > n - 1:
            raise ValueError(f"{k} components cannot be fit on {n - 1} demos per fold")
        full_resp = _full_data_responsibilities(template, data, k, method)
        parts = []
        for lo in range(0, n, fold_chunk):
            folds = torch.arange(lo, min(n, lo + fold_chunk), device=z0.device)
            if method == "update":
                gmm = _downdated(template.em_settings(k), z0, full_resp, folds)
            else:
                init = None if full_resp is None else \
                    full_resp[None].expand(len(folds), -1, -1)
                gmm = template.start_em(data, k, mask=~eye[folds], init_resp=init).run().result()
            parts.append(_predict_folds(template, data.span, gmm, obs, y[folds]))
        traj = torch.cat([p[0] for p in parts])
        comp = torch.cat([p[1] for p in parts])
        errors[k] = ((traj[..., robot] - raw[..., robot]) ** 2).sum(-1).mean(-1).sqrt()
        preds[k], comps[k] = traj, comp
    return LOOCVResult(errors, preds, comps, raw, robot, at)


def _full_data_responsibilities(template: TacProMPMixture, data: FitData, k: int, method: str
                                ) -> Tensor | None:
    """Responsibilities (N, k) of the full-data fit of k components, where the folds need them:
    for ``method="update"``, and as the warm start of ``"warm"`` with more than one component."""
    z0 = data.span.z
    if k == 1:
        return torch.ones(z0.shape[0], 1, dtype=z0.dtype, device=z0.device) \
            if method == "update" else None
    full = template.start_em(data, k).run().result()
    return e_step(z0[None], torch.ones(1, z0.shape[0], dtype=z0.dtype, device=z0.device),
                  full)[0][0]


def _downdated(settings: EMSettings, z0: Tensor, resp: Tensor, folds: Tensor) -> GMM:
    """The fast leave-one-out update: the full-data statistics minus each held-out demo's share,
    and one M-step (eq. 9): the mixtures of the folds ``folds`` (F,)."""
    nk, sz, szz = sufficient_stats(z0[None], resp[None])
    r_out, z_out = resp[folds], z0[folds]                                 # (F, k), (F, r)
    n = torch.full((len(folds),), z0.shape[0] - 1.0, dtype=z0.dtype, device=z0.device)
    return settings.m_step(nk - r_out, sz - r_out[..., None] * z_out[:, None, :],
                           szz - r_out[..., None, None] *
                           (z_out[:, :, None] * z_out[:, None, :])[:, None], n)


def _predict_folds(template: TacProMPMixture, span: WeightSpan, gmm: GMM,
                   obs: ObservationModel, y: Tensor) -> tuple[Tensor, Tensor]:
    """Condition each fold's mixture (batch F) on its held-out observation y (F, m): the most
    probable component's posterior mean trajectory (F, T, D) in raw units, and that component."""
    cm = MixtureConditioning(span.mu0 + gmm.means @ span.factor.T, gmm.covs, gmm.log_weights,
                             span.factor, span.sigma2, obs, y)
    return template.to_raw(template.mean_trajectory(cm.weights_mean())), cm.component


def loocv_rmse(demos, n_components: Iterable[int] = (1, 2, 4, 8),
               layout: Mapping[str, int] | None = None, noise: Mapping[str, float] | None = None,
               **kwargs) -> dict[int, tuple[float, float]]:
    """LOOCV RMSE of the predicted robot (hand + arm) trajectories: {n: (mean, std)}."""
    return loocv(demos, n_components, layout, noise, **kwargs).summary()
