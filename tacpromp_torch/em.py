"""Expectation-Maximisation of a Gaussian mixture in weight space (section II-D, eqs. 8-9).

The EM runs on the coordinates z = U^T (w - mu_0) of the weights in their span (see
``conditioning.py``): for the covariance models here that is exactly EM in the full weight space,
since means and sample covariances never leave the span, while the cost is that of an r-dimensional
mixture (r <= N - 1). Everything is batched over independent fits (restarts, cross-validation folds):
``z`` is (B, N, r) and ``mask`` (B, N) says which demos each fit may use.

Covariance models (``cov_model``), each plus ``reg * I`` (diagonal loading):
  - ``"full"``:   S_d, the responsibility-weighted sample covariance of eq. (9) (sklearn's
                  ``covariance_type="full"`` with ``reg_covar=reg``). Singular without ``reg`` when a
                  component holds fewer demos than dimensions, as in the paper's setting.
  - ``"tied"``:   S_pool = sum_d n_d S_d / n, one covariance shared by all components.
  - ``"shrunk"``: (n_d S_d + kappa S_pool) / (n_d + kappa): the MAP estimate under a
                  normal-inverse-Wishart prior centred on the pooled covariance, kappa pseudo-demos
                  strong. Well-posed with 4 demos per component and 1350 dimensions.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import torch
from torch import Tensor

from .conditioning import cholesky

COV_MODELS = ("full", "tied", "shrunk")
CHUNK = 16    # fits per E-step chunk
MAX_ELEMENTS = 1 << 23  # largest E-step intermediate (64 MB in float64)
EMPTY = 1e-3  # a component with less responsibility than this is re-seeded


@dataclass
class GMM:
    """Mixture parameters, batched: log_weights (B, D), means (B, D, r), covs (B, D, r, r)."""

    log_weights: Tensor
    means: Tensor
    covs: Tensor
    log_likelihood: Tensor | None = None          # (B,) mean per-demo log-likelihood at the end
    history: list[Tensor] = field(default_factory=list)  # per iteration, (B,)
    n_iter: int = 0

    def select(self, index: Tensor) -> "GMM":
        pick = lambda x: x[index]  # noqa: E731
        return GMM(pick(self.log_weights), pick(self.means), pick(self.covs),
                   None if self.log_likelihood is None else pick(self.log_likelihood),
                   [pick(h) for h in self.history], self.n_iter)


def component_log_prob(z: Tensor, means: Tensor, covs: Tensor) -> Tensor:
    """log N(z_i | m_d, C_d): z (B, N, r), means (B, D, r), covs (B, D, r, r) -> (B, N, D)."""
    b, n, r = z.shape
    chol = cholesky(covs, "component covariance")
    logdet = 2 * chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)             # (B, D)
    # demos in chunks: the (B, D, r, chunk) intermediate stays below MAX_ELEMENTS
    chunk = max(1, MAX_ELEMENTS // max(1, b * means.shape[1] * r))
    parts = []
    for i in range(0, n, chunk):
        diff = (z[:, None, i:i + chunk, :] - means[:, :, None, :]).transpose(-1, -2)
        white = torch.linalg.solve_triangular(chol, diff, upper=False)     # (B, D, r, n_i)
        parts.append((white ** 2).sum(-2))                                  # (B, D, n_i)
    maha = torch.cat(parts, -1) if len(parts) > 1 else parts[0]
    return (-0.5 * (maha + logdet[..., None] + r * math.log(2 * math.pi))).transpose(-1, -2)


def e_step(z: Tensor, mask: Tensor, gmm: GMM) -> tuple[Tensor, Tensor]:
    """Responsibilities r_id of eq. (8), in log space. Returns (resp (B, N, D), loglik (B, N))."""
    joint = component_log_prob(z, gmm.means, gmm.covs) + gmm.log_weights[:, None, :]
    loglik = torch.logsumexp(joint, dim=-1)
    resp = torch.exp(joint - loglik[..., None]) * mask[..., None]
    return resp, loglik


def reseed_empty(z: Tensor, mask: Tensor, loglik: Tensor, nk: Tensor, sz: Tensor, szz: Tensor
                 ) -> tuple[Tensor, Tensor, Tensor]:
    """Give every empty component (n_d < EMPTY) the statistics of the demo the mixture explains
    worst, so the M-step re-seeds it there instead of leaving it undefined."""
    empty = nk < EMPTY
    worst = torch.where(mask > 0, loglik, torch.full_like(loglik, math.inf)).argmin(-1)
    zw = z[torch.arange(z.shape[0], device=z.device), worst]                # (B, r)
    nk = torch.where(empty, torch.ones_like(nk), nk)
    sz = torch.where(empty[..., None], zw[:, None, :].expand_as(sz), sz)
    szz = torch.where(empty[..., None, None],
                      (zw[:, :, None] * zw[:, None, :])[:, None].expand_as(szz), szz)
    return nk, sz, szz


def _chunked_e_step(z: Tensor, mask: Tensor, gmm: GMM, chunk: int = CHUNK
                    ) -> tuple[Tensor, Tensor]:
    """e_step over fits in chunks, so the (fits, D, r, N) intermediates stay in cache."""
    if z.shape[0] <= chunk:
        return e_step(z, mask, gmm)
    parts = [e_step(z[i:i + chunk], mask[i:i + chunk],
                    GMM(gmm.log_weights[i:i + chunk], gmm.means[i:i + chunk],
                        gmm.covs[i:i + chunk]))
             for i in range(0, z.shape[0], chunk)]
    return torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])


def sufficient_stats(z: Tensor, resp: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """n_d (B, D), sum_i r_id z_i (B, D, r), sum_i r_id z_i z_i^T (B, D, r, r)."""
    nk = resp.sum(1)
    sz = torch.einsum("bnd,bnr->bdr", resp, z)
    szz = torch.einsum("bnd,bnr,bns->bdrs", resp, z, z)
    return nk, sz, szz


def m_step(nk: Tensor, sz: Tensor, szz: Tensor, n: Tensor, *, cov_model: str, reg: float,
           kappa: float, min_count: float = 1e-6) -> GMM:
    """Eq. (9) from sufficient statistics, with the chosen covariance model.

    A component with (almost) no responsibility keeps a well-posed state: mean at the origin of
    the weight span, pooled covariance, and a tiny weight; callers re-seed it (see ``fit_gmm``).
    """
    r = sz.shape[-1]
    eye = torch.eye(r, device=sz.device, dtype=sz.dtype)
    safe = nk.clamp_min(min_count)
    means = sz / safe[..., None]
    scatter = szz - nk[..., None, None] * means[..., :, None] * means[..., None, :]  # n_d S_d
    pooled = scatter.sum(1) / n[:, None, None]                                      # (B, r, r)
    if cov_model == "full":
        covs = scatter / safe[..., None, None]
    elif cov_model == "tied":
        covs = pooled[:, None].expand_as(scatter)
    elif cov_model == "shrunk":
        covs = (scatter + kappa * pooled[:, None]) / (nk + kappa)[..., None, None]
    else:
        raise ValueError(f"unknown covariance model {cov_model!r}; choose from {COV_MODELS}")
    covs = 0.5 * (covs + covs.transpose(-1, -2)) + reg * eye
    log_weights = torch.log(safe / n[:, None])
    log_weights = log_weights - torch.logsumexp(log_weights, -1, keepdim=True)
    return GMM(log_weights, means, covs)


def kmeans_plusplus(z: Tensor, mask: Tensor, n_components: int, generator: torch.Generator
                    ) -> Tensor:
    """k-means++ seeding, batched over fits: returns centres (B, D, r)."""
    b, n, _ = z.shape
    rows = torch.arange(b, device=z.device)
    prob = mask.to(z.dtype)
    first = torch.multinomial(prob, 1, generator=generator)[:, 0]
    centres = [z[rows, first]]
    d2 = ((z - centres[0][:, None]) ** 2).sum(-1)
    for _ in range(1, n_components):
        w = d2 * mask
        w = torch.where(w.sum(-1, keepdim=True) > 0, w, prob)   # all remaining points coincide
        nxt = torch.multinomial(w, 1, generator=generator)[:, 0]
        centres.append(z[rows, nxt])
        d2 = torch.minimum(d2, ((z - centres[-1][:, None]) ** 2).sum(-1))
    return torch.stack(centres, 1)


def kmeans(z: Tensor, mask: Tensor, centres: Tensor, n_iter: int = 10) -> Tensor:
    """Lloyd iterations from ``centres``; returns hard labels (B, N)."""
    for _ in range(n_iter):
        labels = torch.cdist(z, centres).argmin(-1)
        onehot = torch.nn.functional.one_hot(labels, centres.shape[1]).to(z.dtype) * mask[..., None]
        count = onehot.sum(1)
        new = torch.einsum("bnd,bnr->bdr", onehot, z) / count.clamp_min(1)[..., None]
        centres = torch.where(count[..., None] > 0, new, centres)
    return torch.cdist(z, centres).argmin(-1)


def initial_responsibilities(z: Tensor, mask: Tensor, n_components: int, seed: int) -> Tensor:
    """Hard responsibilities (B, N, D) from k-means++ seeding and Lloyd iterations."""
    gen = torch.Generator(device=z.device).manual_seed(seed)
    labels = kmeans(z, mask, kmeans_plusplus(z, mask, n_components, gen))
    return torch.nn.functional.one_hot(labels, n_components).to(z.dtype) * mask[..., None]


def restarts(z: Tensor, mask: Tensor, n_components: int, n_init: int, seed: int,
             features: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor, int]:
    """Starting points of EM for each of B fits: z (B, N, r) -> (z, mask, resp) repeated per
    restart (B * n_restarts, ...) and n_restarts.

    ``n_init`` restarts come from k-means++ on the weight coordinates. With ``features``
    (B, N, f), e.g. the demos' standardised final states, ``n_init`` more come from k-means++ on
    those: Euclidean k-means on the weights is drawn to the largest variance, which in grasping
    demos is often a nuisance (random start poses, contact timing), while the final state tells
    grasps apart. The likelihood alone then picks the winner, so the extra starts can only find a
    better optimum of the same objective.
    """
    zz = z.repeat_interleave(n_init, 0)
    mm = mask.repeat_interleave(n_init, 0)
    resp = initial_responsibilities(zz, mm, n_components, seed)
    if features is None:
        return zz, mm, resp, n_init
    ff = features.repeat_interleave(n_init, 0)
    resp_f = initial_responsibilities(ff, mm, n_components, seed + 1)
    b, n, r = z.shape
    both = lambda a, c: torch.stack([a.view(b, n_init, *a.shape[1:]),  # noqa: E731
                                     c.view(b, n_init, *c.shape[1:])], 1).flatten(0, 2)
    return both(zz, zz), both(mm, mm), both(resp, resp_f), 2 * n_init


def best_restart(loglik: Tensor) -> Tensor:
    """Index of the best restart per fit, loglik (B, n): the first within 1e-9 (relative) of the
    maximum, so restarts that reach the same optimum (up to a relabelling) do not compete on
    rounding noise, and a sum in another order (another process count) picks the same one."""
    top = loglik.max(-1, keepdim=True).values
    near = loglik >= top - 1e-9 * (1 + top.abs())
    return near.to(torch.int8).argmax(-1)


def converged(mean_ll: Tensor, prev: Tensor, tol: float) -> Tensor:
    """The stopping rule of every EM here: relative change of the mean log-likelihood < tol."""
    return (mean_ll - prev).abs() < tol * (1 + mean_ll.abs())


def fit_gmm(z: Tensor, mask: Tensor | None, n_components: int, *, n_init: int = 3,
            max_iter: int = 100, tol: float = 1e-6, cov_model: str = "shrunk",
            reg: float = 1e-6, kappa: float = 4.0, seed: int = 0,
            callback: Callable[[int, Tensor], None] | None = None,
            init_resp: Tensor | None = None, init_features: Tensor | None = None) -> GMM:
    """Fit a mixture to each of the B point sets z (B, N, r) (demos with mask False left out).

    ``n_init`` k-means++ restarts per fit run as one batch; with ``init_features`` (B, N, f)
    another ``n_init`` restarts are seeded by k-means++ on those features (see ``restarts``). The
    restart with the highest final log-likelihood wins. ``init_resp`` (B, N, D) starts EM from
    given responsibilities instead. Returns a GMM with batch B.
    """
    if cov_model not in COV_MODELS:
        raise ValueError(f"unknown covariance model {cov_model!r}; choose from {COV_MODELS}")
    b, n, r = z.shape
    if mask is None:
        mask = torch.ones(b, n, dtype=torch.bool, device=z.device)
    counts = mask.sum(-1)
    if int(counts.min()) < n_components:
        raise ValueError(f"fewer demonstrations ({int(counts.min())}) than mixture components "
                         f"({n_components})")
    maskf = mask.to(z.dtype)
    if init_resp is None:
        zz, mm, resp, n_init = restarts(z, maskf, n_components, n_init, seed, init_features)
    else:
        zz, mm, resp, n_init = z, maskf, init_resp * maskf[..., None], 1
    nn_ = mm.sum(-1)
    gmm = m_step(*sufficient_stats(zz, resp), nn_, cov_model=cov_model, reg=reg, kappa=kappa)
    # Fits that have converged leave the batch: only the active ones are iterated further.
    active = torch.arange(zz.shape[0], device=z.device)
    prev = torch.full((zz.shape[0],), -math.inf, dtype=z.dtype, device=z.device)
    history, it = [], 0
    for it in range(1, max_iter + 1):
        za, ma, na = zz[active], mm[active], nn_[active]
        sub = GMM(gmm.log_weights[active], gmm.means[active], gmm.covs[active])
        resp, loglik = _chunked_e_step(za, ma, sub)
        mean_ll = (loglik * ma).sum(-1) / na
        current = prev.clone()
        current[active] = mean_ll
        history.append(current)
        if callback is not None:
            callback(it, current)
        nk, sz, szz = sufficient_stats(za, resp)
        empty = nk < EMPTY
        if bool(empty.any()):
            nk, sz, szz = reseed_empty(za, ma, loglik, nk, sz, szz)
        new = m_step(nk, sz, szz, na, cov_model=cov_model, reg=reg, kappa=kappa)
        gmm.log_weights[active], gmm.means[active], gmm.covs[active] = \
            new.log_weights, new.means, new.covs
        done = converged(mean_ll, prev[active], tol) & ~empty.any(-1)
        prev = current
        active = active[~done]
        if active.numel() == 0:
            break
    _, loglik = e_step(zz, mm, gmm)
    final = (loglik * mm).sum(-1) / nn_
    gmm.log_likelihood, gmm.history, gmm.n_iter = final, history, it
    if n_init > 1:
        best = best_restart(final.view(b, n_init)) + torch.arange(b, device=z.device) * n_init
        gmm = gmm.select(best)
    return gmm
