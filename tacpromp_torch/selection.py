"""Model selection: leave-one-out cross-validation RMSE against the number of components
(paper section III-A.2, Figs. 5 and 8)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Mapping

import torch
from torch import Tensor

from . import conditioning as cond
from .em import e_step, fit_gmm, m_step, sufficient_stats
from .mixture import TacProMPMixture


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
    component and an approximation beyond; tests/test_core.py measures how close it is.
    """
    if method not in ("refit", "update"):
        raise ValueError(f"method must be 'refit' or 'update', got {method!r}")
    template = TacProMPMixture(1, layout, noise, **model_kwargs)
    raw, normalised = template.preprocess(demos, fit=True)
    n = raw.shape[0]
    span = template.span(template.weights(normalised))
    mu0, factor, z0 = span.mu0, span.factor, span.z                      # z0 (N, r)
    feats = template.init_features(normalised)
    template.factor = factor
    template.sigma2 = torch.tensor(span.sigma2, dtype=z0.dtype, device=z0.device)
    target = raw[:, at, template.layout.channels(condition_on)]            # (F, c)
    obs, y, _, _ = template._observation({condition_on: target}, at)
    robot = [c for g in template.layout.sizes if g != condition_on
             for c in template.layout.channels(g)]
    hu = obs.project_factor(factor)
    ht_resid = obs.transpose_dense() - factor @ hu.T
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
        template.n_components = k
        full_resp = None
        if k > 1 and (method == "update" or warm_start):
            full = template._fit_mixture(z0[None], features=None if feats is None else feats[None])
            full_resp = e_step(z0[None], torch.ones(1, n, dtype=z0.dtype), full)[0][0]  # (N, k)
        elif method == "update":
            full_resp = torch.ones(n, 1, dtype=z0.dtype)
        if method == "update":
            stats = sufficient_stats(z0[None], full_resp[None])
        parts = []
        for lo in range(0, n, fold_chunk):
            folds = torch.arange(lo, min(n, lo + fold_chunk), device=z0.device)
            f = len(folds)
            if method == "update":
                r_out = full_resp[folds]                                     # (f, k)
                z_out = z0[folds]
                gmm = m_step(stats[0] - r_out,
                             stats[1] - r_out[..., None] * z_out[:, None, :],
                             stats[2] - r_out[..., None, None] *
                             (z_out[:, :, None] * z_out[:, None, :])[:, None],
                             torch.full((f,), n - 1.0, dtype=z0.dtype, device=z0.device),
                             cov_model=template.covariance, reg=template.reg,
                             kappa=template.shrinkage)
            else:
                z = z0[None].expand(f, -1, -1)
                mask = ~eye[folds]
                if full_resp is not None:
                    gmm = fit_gmm(z, mask, k, init_resp=full_resp[None].expand(f, -1, -1),
                                  max_iter=template.max_iter, tol=template.tol,
                                  cov_model=template.covariance, reg=template.reg,
                                  kappa=template.shrinkage)
                else:
                    gmm = template._fit_mixture(
                        z, mask=mask, features=None if feats is None
                        else feats[None].expand(f, -1, -1))
            parts.append(_predict_folds(template, gmm, obs, hu, ht_resid, mu0, factor, y[folds]))
        traj = torch.cat([p[0] for p in parts])
        comp = torch.cat([p[1] for p in parts])
        errors[k] = ((traj[..., robot] - raw[..., robot]) ** 2).sum(-1).mean(-1).sqrt()
        preds[k], comps[k] = traj, comp
    return LOOCVResult(errors, preds, comps, raw)


def _predict_folds(template, gmm, obs, hu, ht_resid, mu0, factor, y):
    """Condition each fold's mixture (batch F) on its held-out observation y (F, m): the most
    probable component's posterior mean trajectory (F, T, D) in raw units, and that component."""
    f = y.shape[0]
    rows = torch.arange(f, device=y.device)
    means = mu0 + gmm.means @ factor.T                                     # (F, k, P)
    c_hut = gmm.covs @ hu.T                                                # (F, k, r, m)
    chol = cond.innovation_cholesky(hu, c_hut, template.sigma2, obs)       # (F, k, m, m)
    prior_obs = obs.project_mean(means)                                    # (F, k, m)
    log_marg = cond.log_marginal(cond.Conditioned(None, chol, prior_obs), y[:, None, :])
    comp = (log_marg + gmm.log_weights).argmax(-1)                         # (F,)
    cross = factor @ c_hut[rows, comp] + template.sigma2 * ht_resid        # (F, P, m)
    mom = cond.Conditioned(cross, chol[rows, comp], prior_obs[rows, comp])
    w_new = cond.posterior_mean(means[rows, comp], mom, y)                 # (F, P)
    traj = torch.einsum("tk,fdk->ftd", template.basis.to(w_new),
                        w_new.view(f, template.num_channels, -1))
    return template._to_raw(traj), comp


def loocv_rmse(demos, n_components: Iterable[int] = (1, 2, 4, 8),
               layout: Mapping[str, int] | None = None, noise: Mapping[str, float] | None = None,
               **kwargs) -> dict[int, tuple[float, float]]:
    """LOOCV RMSE of the predicted robot (hand + arm) trajectories: {n: (mean, std)}."""
    return loocv(demos, n_components, layout, noise, **kwargs).summary()
