"""Model selection: leave-one-out cross-validation RMSE against the number of components
(paper section III-A.2, Figs. 5 and 8)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Mapping

import torch
from torch import Tensor

from . import conditioning as cond
from .em import e_step, fit_gmm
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
          at: int = -1, progress: bool = False, warm_start: bool = True,
          **model_kwargs) -> LOOCVResult:
    """Leave each demo out in turn, fit on the rest, condition on the held-out demo's
    ``condition_on`` group at step ``at``, pick the most probable component (eq. 10) and score the
    predicted trajectory of every other group (hand and arm: the robot) against the held-out
    demo, as sqrt(mean_t ||q_pred - q_true||^2) in raw units.

    All folds of one candidate are fit as one batch. The folds share the demos' weight span and
    the tactile min-max scaling, both fit once on all demos: the span is exact for every fold
    (each fold's covariances live inside it), while the scaling is a fixed feature transform.

    ``warm_start=True`` (default) starts each fold's EM from the responsibilities of the
    full-data fit (with its ``n_init`` restarts) minus the held-out demo, and runs EM to
    convergence on the fold's demos alone; this is about 10x faster than ``warm_start=False``,
    which gives every fold its own k-means++ restarts. The held-out demo influences only the
    starting point, never the fitted statistics.
    """
    template = TacProMPMixture(1, layout, noise, **model_kwargs)
    raw, normalised = template.preprocess(demos, fit=True)
    n = raw.shape[0]
    span = template.span(template.weights(normalised))
    mu0, factor = span.mu0, span.factor
    z = span.z[None].expand(n, -1, -1).contiguous()                      # (F, N, r)
    mask = ~torch.eye(n, dtype=torch.bool, device=z.device)                # fold f leaves out f
    feats = template.init_features(normalised)
    feats = None if feats is None else feats[None].expand(n, -1, -1).contiguous()
    template.factor = factor
    template.sigma2 = torch.tensor(span.sigma2, dtype=z.dtype, device=z.device)
    target = raw[:, at, template.layout.channels(condition_on)]            # (F, c)
    obs, y, _, _ = template._observation({condition_on: target}, at)
    robot = [c for g in template.layout.sizes if g != condition_on
             for c in template.layout.channels(g)]
    hu = obs.project_factor(factor)
    ht_resid = obs.transpose_dense() - factor @ hu.T
    rows = torch.arange(n, device=z.device)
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
        if warm_start and k > 1:
            full = template._fit_mixture(z[:1], features=None if feats is None else feats[:1])
            resp, _ = e_step(z[:1], torch.ones_like(mask[:1], dtype=z.dtype), full)
            gmm = fit_gmm(z, mask, k, init_resp=resp.expand(n, -1, -1), max_iter=template.max_iter,
                          tol=template.tol, cov_model=template.covariance, reg=template.reg,
                          kappa=template.shrinkage)
        else:
            gmm = template._fit_mixture(z, mask=mask, features=feats)
        means = mu0 + gmm.means @ factor.T                                 # (F, k, P)
        c_hut = gmm.covs @ hu.T                                            # (F, k, r, m)
        hsh = hu @ c_hut + template.sigma2 * (obs.gram() - hu @ hu.T)
        chol = cond.cholesky(hsh + torch.diag_embed(obs.noise_diag()), "innovation covariance")
        prior_obs = obs.project_mean(means)                                # (F, k, m)
        log_marg = cond.log_marginal(cond.Conditioned(None, chol, prior_obs), y[:, None, :])
        comp = (log_marg + gmm.log_weights).argmax(-1)                     # (F,)
        cross = factor @ c_hut[rows, comp] + template.sigma2 * ht_resid    # (F, P, m)
        mom = cond.Conditioned(cross, chol[rows, comp], prior_obs[rows, comp])
        w_new = cond.posterior_mean(means[rows, comp], mom, y)             # (F, P)
        traj = torch.einsum("tk,fdk->ftd", template.basis.to(w_new),
                            w_new.view(n, template.num_channels, -1))
        traj = template._to_raw(traj)
        errors[k] = ((traj[..., robot] - raw[..., robot]) ** 2).sum(-1).mean(-1).sqrt()
        preds[k], comps[k] = traj, comp
    return LOOCVResult(errors, preds, comps, raw)


def loocv_rmse(demos, n_components: Iterable[int] = (1, 2, 4, 8),
               layout: Mapping[str, int] | None = None, noise: Mapping[str, float] | None = None,
               **kwargs) -> dict[int, tuple[float, float]]:
    """LOOCV RMSE of the predicted robot (hand + arm) trajectories: {n: (mean, std)}."""
    return loocv(demos, n_components, layout, noise, **kwargs).summary()
