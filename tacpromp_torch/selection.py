"""Model selection: leave-one-out cross-validation RMSE against the number of components
(paper section III-A.2, Figs. 5 and 8)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Mapping

import torch
from torch import Tensor

from .conditioning import MixtureConditioning, ObservationModel
from .em import GMM, EMSettings, e_step, sufficient_stats
from .mixture import FitData, TacProMPMixture, WeightSpan


@dataclass
class LOOCVResult:
    """Per candidate: RMSE of every held-out demo (N,), its predicted trajectory (N, T, D) in
    raw units, and the component it was assigned to (N,)."""

    errors: dict[int, Tensor]
    predictions: dict[int, Tensor]
    components: dict[int, Tensor]
    ground_truth: Tensor

    def summary(self) -> dict[int, tuple[float, float]]:
        return {n: (float(e.mean()), float(e.std())) for n, e in self.errors.items()}


def loocv(demos, n_components: Iterable[int], layout: Mapping[str, int] | None = None,
          noise: Mapping[str, float] | None = None, condition_on: str = "tactile",
          at: int = -1, progress: bool = False, method: str = "refit", warm_start: bool = True,
          fold_chunk: int = 32, **model_kwargs) -> LOOCVResult:
    """Leave each demo out in turn, fit on the rest, condition on the held-out demo's
    ``condition_on`` group at step ``at``, pick the most probable component (eq. 10) and score the
    predicted trajectory of every other group (hand and arm: the robot) against the held-out
    demo, as sqrt(mean_t ||q_pred - q_true||^2) in raw units.

    The folds are fit in batches of ``fold_chunk``. They share the demos' weight span and the
    tactile min-max scaling, both fit once on all demos: the span is exact for every fold (each
    fold's covariances live inside it), while the scaling is a fixed feature transform.

    ``method="refit"`` (default) runs EM on every fold's demos to convergence. With
    ``warm_start=True`` (default) it starts from the responsibilities of the full-data fit (with
    its restarts) minus the held-out demo: the held-out demo influences only the starting point,
    never the fitted statistics; ``warm_start=False`` gives every fold its own restarts (slower).
    ``method="update"`` is the fast leave-one-out update: the held-out demo's responsibilities
    are subtracted from the full-data fit's sufficient statistics and one M-step gives the fold's
    mixture (the other demos' responsibilities are not re-estimated). It is exact for one
    component and an approximation beyond.
    """
    if method not in ("refit", "update"):
        raise ValueError(f"method must be 'refit' or 'update', got {method!r}")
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
        full_resp = _full_data_responsibilities(template, data, k, method, warm_start)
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
    return LOOCVResult(errors, preds, comps, raw)


def _full_data_responsibilities(template: TacProMPMixture, data: FitData, k: int, method: str,
                                warm_start: bool) -> Tensor | None:
    """Responsibilities (N, k) of the full-data fit of k components, where the folds need them:
    for ``method="update"``, and as the warm start of ``"refit"`` with more than one component."""
    z0 = data.span.z
    if k == 1:
        return torch.ones(z0.shape[0], 1, dtype=z0.dtype, device=z0.device) \
            if method == "update" else None
    if method == "refit" and not warm_start:
        return None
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
