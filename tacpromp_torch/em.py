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
  - ``"shrunk"``: (n_d S_d + kappa S_pool) / (n_d + kappa): linear shrinkage of each
                  component's covariance towards the pooled within-component covariance S_pool of
                  the same M-step, kappa / (n_d + kappa) of the way (the regularised
                  discriminant analysis of Friedman, 1989). Well-posed with 4 demos per
                  component in a span of 60 dimensions, where S_d alone is singular.

What ``"shrunk"`` is not: it is not a MAP estimate, and its EM is not the EM of any objective.
Matching (n_d S_d + kappa S_pool) / (n_d + kappa) with an inverse-Wishart prior needs
nu = kappa - r - 1 < 0 (an improper prior), S_pool is re-estimated from the current
responsibilities in every M-step (a prior may not depend on them), and the means are not shrunk.
A proper inverse-Wishart prior (nu > r - 1) would weigh more than 2r pseudo-demos, in the
r ~ N - 1 dimensional span of N demos more than all demos of a component together, so
it is not used. Consequences, stated where they matter: the iteration is a fixed-point iteration
whose mean log-likelihood may decrease (measured on overlapping synthetic data, ``tests/model/
test_em.py``: in about a quarter of the iterations, by up to 1e-2 nats per demo); it stops by the
same rules (relative change below ``tol``, or a fixed point); restarts are ranked by the mean
log-likelihood of the demos under the mixture each one returns, the measure of fit that the
estimator regularises and that the reported ``log_likelihood_`` is. ``"full"`` (plus ``reg``)
and ``"tied"`` are maximum-likelihood EM, whose log-likelihood never decreases (tested).

:class:`EMState` is the one EM loop: initialisation (restarts), E-step statistics, M-step,
re-seeding of empty components, convergence, the choice of the best restart and the closed-form
one-component case. :func:`fit_gmm` drives it in a plain loop; ``lightning.EMModule`` drives the
same object one iteration per epoch, summing the statistics over batches and processes.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor, nn

from .conditioning import cholesky

COV_MODELS = ("full", "tied", "shrunk")
CHUNK = 16    # fits per E-step chunk
MAX_ELEMENTS = 1 << 23  # largest E-step intermediate (64 MB in float64)
GROUP = 32    # component covariances factorised and used together (in cache) in the E-step
EMPTY = 1e-3  # a component with less responsibility than this is re-seeded


@dataclass
class GMM:
    """Mixture parameters, batched: log_weights (B, D), means (B, D, r), covs (B, D, r, r)."""

    log_weights: Tensor
    means: Tensor
    covs: Tensor
    log_likelihood: Tensor | None = None   # (B,) mean per-demo log-likelihood at the end
    history: Tensor | None = None          # (n_iter, B) mean log-likelihood per iteration
    n_iter: int = 0

    def select(self, index: Tensor) -> "GMM":
        pick = lambda x: None if x is None else x[index]  # noqa: E731
        history = None if self.history is None else self.history[:, index]
        return GMM(pick(self.log_weights), pick(self.means), pick(self.covs),
                   pick(self.log_likelihood), history, self.n_iter)


def component_log_prob(z: Tensor, means: Tensor, covs: Tensor) -> Tensor:
    """log N(z_i | m_d, C_d): z (B, N, r), means (B, D, r), covs (B, D, r, r) -> (B, N, D).

    The B * D components run in groups of ``GROUP``: each group's Cholesky factors are used for
    its triangular solves while they are still in cache (a factor is the same whatever group it
    is computed in; a factorisation that needs jitter gets it within its group)."""
    b, n, r = z.shape
    d = means.shape[1]
    flat_covs, flat_means = covs.reshape(b * d, r, r), means.reshape(b * d, r)
    out = z.new_empty(b * d, n)
    const = r * math.log(2 * math.pi)
    # demos in chunks: the (GROUP, r, chunk) intermediate stays below MAX_ELEMENTS
    chunk = max(1, MAX_ELEMENTS // (GROUP * r))
    for lo in range(0, b * d, GROUP):
        hi = min(b * d, lo + GROUP)
        chol = cholesky(flat_covs[lo:hi], "component covariance")
        logdet = 2 * chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)          # (G,)
        fit = torch.arange(lo, hi, device=z.device) // d
        for i in range(0, n, chunk):
            diff = (z[fit, i:i + chunk] - flat_means[lo:hi, None, :]).transpose(-1, -2)
            white = torch.linalg.solve_triangular(chol, diff, upper=False)  # (G, r, n_i)
            out[lo:hi, i:i + chunk] = -0.5 * (white.square_().sum(-2) + logdet[:, None] + const)
    return out.view(b, d, n).transpose(-1, -2)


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


def sufficient_stats(z: Tensor, resp: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """n_d (B, D), sum_i r_id z_i (B, D, r), sum_i r_id z_i z_i^T (B, D, r, r)."""
    nk = resp.sum(1)
    sz = torch.einsum("bnd,bnr->bdr", resp, z)
    return nk, sz, second_moments(z, resp)


def second_moments(z: Tensor, resp: Tensor) -> Tensor:
    """sum_i r_id z_i z_i^T: (B, D, r, r) for z (B, N, r), resp (B, N, D)."""
    return torch.einsum("bnd,bnr,bns->bdrs", resp, z, z)


def is_hard(resp: Tensor) -> bool:
    """Every demo belongs wholly to at most one component (k-means starts)."""
    return bool(((resp == 0) | (resp == 1)).all()) and bool((resp.sum(-1) <= 1).all())


def hard_m_step(z: Tensor, resp: Tensor, n: Tensor, settings: "EMSettings") -> GMM:
    """:func:`m_step` of hard responsibilities (B, N, D) (k-means starts), without padding.

    Each demo is centred on its component's mean once, (B, N, r); the pooled scatter is one
    product of those over all demos, and the components' scatters n_d S_d are products of their
    own members only: the (fit, component) pairs with the same count c form one batch, whose
    (r, c) x (c, r) products are added straight onto the rest of the covariance (the shrinkage
    term and ``reg * I``), one pass per pair instead of one per term. Equal to :func:`m_step` of
    :func:`sufficient_stats` up to rounding (the sums run in another order)."""
    if settings.cov_model not in COV_MODELS:
        raise ValueError(f"unknown covariance model {settings.cov_model!r}; choose from "
                         f"{COV_MODELS}")
    b, npts, r = z.shape
    d = resp.shape[-1]
    nk = resp.sum(1)
    sz = torch.einsum("bnd,bnr->bdr", resp, z)
    safe = nk.clamp_min(1e-6)
    means = sz / safe[..., None]
    member = resp.sum(-1) > 0                                             # (B, N)
    label = resp.argmax(-1)
    fit = torch.arange(b, device=z.device)
    centred = torch.where(member[..., None], z - means[fit[:, None], label], 0.0)
    pooled = centred.transpose(-1, -2) @ centred / n[:, None, None]      # (B, r, r)
    if settings.cov_model == "tied":
        covs = pooled[:, None].repeat(1, d, 1, 1)
    elif settings.cov_model == "full":
        covs = z.new_zeros(b, d, r, r)
    else:  # the shrinkage term kappa S_pool / (n_d + kappa), then each n_d S_d / (n_d + kappa)
        covs = torch.mul(pooled[:, None], (settings.kappa / (nk + settings.kappa))[..., None, None])
    covs.diagonal(dim1=-2, dim2=-1).add_(settings.reg)
    if settings.cov_model != "tied":
        count = nk.round().long()                                         # (B, D) exact integers
        # members of each component contiguous: demos sorted by label (non-members last)
        order = torch.where(member, label, d).argsort(dim=-1, stable=True)  # (B, N)
        first = count.cumsum(-1) - count                                  # (B, D)
        flat = covs.view(b * d, r, r)
        for c in count.unique().tolist():
            if c == 0:
                continue
            fb, fd = (count == c).nonzero(as_tuple=True)                   # pairs with c members
            rows = order[fb[:, None], first[fb, fd][:, None] + torch.arange(c, device=z.device)]
            x = centred[fb[:, None], rows]                                    # (P, c, r)
            alpha = 1.0 / (c if settings.cov_model == "full" else c + settings.kappa)
            flat.index_add_(0, fb * d + fd, x.transpose(-1, -2) @ x, alpha=alpha)
    log_weights = torch.log(safe / n[:, None])
    log_weights = log_weights - torch.logsumexp(log_weights, -1, keepdim=True)
    return GMM(log_weights, means, covs)


def diagonal_m_step(nk: Tensor, sz: Tensor, sdiag: Tensor, n: Tensor, settings: "EMSettings",
                    min_count: float = 1e-6) -> tuple[Tensor, Tensor, Tensor]:
    """The log-weights (B, D), means (B, D, r) and covariance diagonals (B, D, r) that
    :func:`m_step` would return, from n_d, sum_i r_id z_i and sum_i r_id z_i^2 (B, D, r) only:
    what decides whether a fit sits at a fixed point, at a cost of D N r."""
    safe = nk.clamp_min(min_count)
    means = sz / safe[..., None]
    scatter = sdiag - nk[..., None] * means * means
    pooled = scatter.sum(1) / n[:, None]
    if settings.cov_model == "full":
        var = scatter / safe[..., None]
    elif settings.cov_model == "tied":
        var = pooled[:, None].expand_as(scatter)
    else:
        var = (scatter + settings.kappa * pooled[:, None]) / (nk + settings.kappa)[..., None]
    log_weights = torch.log(safe / n[:, None])
    log_weights = log_weights - torch.logsumexp(log_weights, -1, keepdim=True)
    return log_weights, means, var + settings.reg


def m_step(nk: Tensor, sz: Tensor, szz: Tensor, n: Tensor, *, cov_model: str,
           reg: float, kappa: float, min_count: float = 1e-6, symmetric: bool = True) -> GMM:
    """Eq. (9) from sufficient statistics, with the chosen covariance model.

    A component with (almost) no responsibility keeps a well-posed state: mean at the origin of
    the weight span, pooled covariance, and a tiny weight; ``EMState.update`` re-seeds it.
    Every pass over the (B, D, r, r) covariances is one fused operation (this is the cost of a
    fit). With ``symmetric=False`` the covariances are symmetric only up to rounding (the
    Cholesky factorisations of the E-step read the lower triangle only); :meth:`EMState.result`
    symmetrises what it returns.
    """
    if cov_model not in COV_MODELS:
        raise ValueError(f"unknown covariance model {cov_model!r}; choose from {COV_MODELS}")
    safe = nk.clamp_min(min_count)
    means = sz / safe[..., None]
    # n_d S_d = sum_i r_id z_i z_i^T - n_d m_d m_d^T
    scatter = torch.addcmul(szz, (nk[..., None] * means)[..., :, None], means[..., None, :],
                            value=-1.0)
    pooled = scatter.sum(1) / n[:, None, None]                                      # (B, r, r)
    if cov_model == "full":
        covs = scatter.div_(safe[..., None, None])
    elif cov_model == "tied":
        covs = pooled[:, None].repeat(1, nk.shape[1], 1, 1)
    else:  # shrunk: (n_d S_d + kappa S_pool) / (n_d + kappa)
        w = 1.0 / (nk + kappa)
        covs = scatter.mul_(w[..., None, None]).addcmul_((kappa * w)[..., None, None],
                                                          pooled[:, None])
    if symmetric:
        covs = symmetrise(covs)
    covs.diagonal(dim1=-2, dim2=-1).add_(reg)
    log_weights = torch.log(safe / n[:, None])
    log_weights = log_weights - torch.logsumexp(log_weights, -1, keepdim=True)
    return GMM(log_weights, means, covs)


def symmetrise(covs: Tensor) -> Tensor:
    """(C + C^T) / 2 of covariances (..., r, r)."""
    return 0.5 * (covs + covs.transpose(-1, -2))


def inverse_cdf(weights: Tensor, u: Tensor) -> Tensor:
    """Draw one index per row of ``weights`` (B, N) (non-negative, not all zero) from the
    uniforms ``u`` (B,) in [0, 1): the first index whose cumulative weight exceeds u * total.
    Entries of weight zero are never drawn."""
    cdf = weights.cumsum(-1)
    pick = torch.searchsorted(cdf, (u * cdf[:, -1])[:, None], right=True)[:, 0]
    return pick.clamp(max=weights.shape[-1] - 1)


def kmeans_plusplus(z: Tensor, mask: Tensor, n_components: int, uniforms: Tensor) -> Tensor:
    """k-means++ seeding, batched over fits: returns centres (B, D, r).

    ``uniforms`` (B, D) in [0, 1) drive the draws (inverse CDF), so a fit's seeding depends only
    on its own points and uniforms, never on the other fits of the batch: a fit alone and the same
    fit inside a batch (restarts, cross-validation folds) are seeded identically."""
    b, n, _ = z.shape
    rows = torch.arange(b, device=z.device)
    prob = mask.to(z.dtype)
    first = inverse_cdf(prob, uniforms[:, 0])
    centres = [z[rows, first]]
    d2 = sq_norms(z, centres[0])
    for j in range(1, n_components):
        w = d2 * mask
        w = torch.where(w.sum(-1, keepdim=True) > 0, w, prob)   # all remaining points coincide
        nxt = inverse_cdf(w, uniforms[:, j])
        centres.append(z[rows, nxt])
        d2 = torch.minimum(d2, sq_norms(z, centres[-1]), out=d2)
    return torch.stack(centres, 1)


def sq_norms(z: Tensor, centre: Tensor) -> Tensor:
    """||z_i - c||^2 (B, N) of points z (B, N, r) to one centre per fit c (B, r)."""
    return torch.sub(z, centre[:, None]).square_().sum(-1)


def kmeans(z: Tensor, mask: Tensor, centres: Tensor, n_iter: int = 10) -> Tensor:
    """At most ``n_iter`` Lloyd iterations from ``centres`` (fewer once no label changes);
    returns hard labels (B, N)."""
    previous = None
    for _ in range(n_iter):
        labels = sq_distances(z, centres).argmin(-1)
        if previous is not None and torch.equal(labels, previous):
            return labels      # the centres would not move again
        previous = labels
        onehot = torch.nn.functional.one_hot(labels, centres.shape[1]).to(z.dtype) * mask[..., None]
        count = onehot.sum(1)
        new = torch.einsum("bnd,bnr->bdr", onehot, z) / count.clamp_min(1)[..., None]
        centres = torch.where(count[..., None] > 0, new, centres)
    return sq_distances(z, centres).argmin(-1)


def sq_distances(z: Tensor, centres: Tensor) -> Tensor:
    """Euclidean distances (B, N, D) of points z (B, N, r) to centres (B, D, r), computed per
    pair from differences (no Gram-matrix shortcut, whose rounding depends on the batch): a fit
    alone and inside a batch get the same distances."""
    return torch.cdist(z, centres, compute_mode="donot_use_mm_for_euclid_dist")


def restart_uniforms(n_restarts: int, n_components: int, seed: int, like: Tensor) -> Tensor:
    """The uniforms (n_restarts, D) that seed restart j of every fit: drawn on the CPU from a
    generator seeded with ``seed`` (the same numbers on every device), then moved to the device
    and dtype of ``like``."""
    gen = torch.Generator().manual_seed(seed)
    u = torch.rand(n_restarts, n_components, generator=gen, dtype=torch.float64)
    return u.to(device=like.device, dtype=like.dtype)


def initial_responsibilities(z: Tensor, mask: Tensor, n_components: int, seed: int,
                             n_restarts: int = 1) -> Tensor:
    """Hard responsibilities (B, N, D) from k-means++ seeding and Lloyd iterations. The B fits
    are ``n_restarts`` consecutive restarts of B / n_restarts problems; restart j of every problem
    uses the j-th row of :func:`restart_uniforms`."""
    u = restart_uniforms(n_restarts, n_components, seed, z).repeat(z.shape[0] // n_restarts, 1)
    labels = kmeans(z, mask, kmeans_plusplus(z, mask, n_components, u))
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
    resp = initial_responsibilities(zz, mm, n_components, seed, n_init)
    if features is None:
        return zz, mm, resp, n_init
    ff = features.repeat_interleave(n_init, 0)
    resp_f = initial_responsibilities(ff, mm, n_components, seed + 1, n_init)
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


def unchanged(new: Tensor, old: Tensor) -> Tensor:
    """Per fit (first axis): every entry of ``new`` equals ``old`` to rounding, i.e. within
    1000 ulp relative (sums of the same statistics in another order, as in batches or
    processes, still compare equal)."""
    tol = 1e3 * torch.finfo(new.dtype).eps
    return ((new - old).abs() <= tol * (1 + old.abs())).flatten(1).all(-1)


def converged(mean_ll: Tensor, prev: Tensor, tol: float) -> Tensor:
    """The stopping rule of every EM here: relative change of the mean log-likelihood < tol."""
    return (mean_ll - prev).abs() < tol * (1 + mean_ll.abs())




@dataclass(frozen=True)
class EMSettings:
    """What an EM fit is asked for: D components, the covariance model and the stopping rule."""

    n_components: int
    cov_model: str = "shrunk"
    reg: float = 1e-6
    kappa: float = 4.0
    tol: float = 1e-6
    max_iter: int = 100

    def __post_init__(self):
        if self.cov_model not in COV_MODELS:
            raise ValueError(f"unknown covariance model {self.cov_model!r}; choose from "
                             f"{COV_MODELS}")

    def m_step(self, nk: Tensor, sz: Tensor, szz: Tensor, n: Tensor,
               symmetric: bool = True) -> GMM:
        """Eq. (9) with these settings (see :func:`m_step`)."""
        return m_step(nk, sz, szz, n, cov_model=self.cov_model, reg=self.reg, kappa=self.kappa,
                      symmetric=symmetric)


@dataclass
class Statistics:
    """The E-step of the active fits (A of them) over a set of demos: sums over those demos, so
    the statistics of disjoint sets (batches, processes) add up to those of their union.

    ``szz`` may be left out (``EMState.statistics(full=False)``): then ``resp`` and ``z`` are kept
    so that :meth:`EMState.update` forms it only for the fits that are not at a fixed point."""

    nk: Tensor       # (A, D)        sum_i r_id
    sz: Tensor       # (A, D, r)     sum_i r_id z_i
    szz: Tensor | None  # (A, D, r, r)  sum_i r_id z_i z_i^T
    loglik: Tensor   # (A, N)        log p(z_i) of every demo of the set, 0 for the others
    sdiag: Tensor    # (A, D, r)     sum_i r_id z_i^2 (the diagonal of szz)
    resp: Tensor | None = None   # (A, N, D) when szz is left out
    z: Tensor | None = None      # (A, N, r) when szz is left out

    def fields(self) -> tuple[Tensor, ...]:
        if self.szz is None:
            raise ValueError("statistics without second moments (full=False) cannot be summed")
        return self.nk, self.sz, self.szz, self.loglik, self.sdiag

    def map(self, fn: Callable[[Tensor], Tensor]) -> "Statistics":
        """Apply ``fn`` to every field, e.g. a sum across processes."""
        return Statistics(*(fn(x) for x in self.fields()))

    def __add__(self, other: "Statistics") -> "Statistics":
        return Statistics(*(a + b for a, b in zip(self.fields(), other.fields())))

    def second_moments(self, rows: Tensor) -> Tensor:
        """szz of the fits ``rows`` (of the A active ones)."""
        if self.szz is not None:
            return self.szz[rows]
        return second_moments(self.z[rows], self.resp[rows])


class EMState(nn.Module):
    """The state of B independent EM fits and the one EM iteration that advances them.

    ``start`` sets the starting points (``n_init`` k-means++ restarts per fit, see
    :func:`restarts`; given responsibilities; or the closed form for one component) and the
    first M-step. Then, until ``update`` returns True: ``statistics`` runs the E-step (eq. 8) of
    the fits still iterating, on all demos or a subset of them, and ``update`` takes the
    statistics summed over all demos: it records the mean log-likelihood, re-seeds empty
    components, runs the M-step (eq. 9) and retires the fits that have converged. ``result``
    picks the best restart of every fit. Everything that changes lives in buffers, so a
    checkpoint of a module holding an EMState resumes the fit.
    """

    def __init__(self, settings: EMSettings):
        super().__init__()
        self.settings = settings
        self.n_restarts = 1

    def start(self, z: Tensor, mask: Tensor | None = None, *, n_init: int = 1, seed: int = 0,
              features: Tensor | None = None, init_resp: Tensor | None = None) -> "EMState":
        """Starting points for each of the point sets z (B, N, r) (demos with mask False left
        out). With ``init_resp`` (B, N, D) EM starts from those responsibilities; one component
        starts from (and, in closed form, ends at) the mean and covariance of the demos;
        otherwise ``n_init`` restarts per fit run as one batch, ``n_init`` more seeded on
        ``features`` (B, N, f) if given (see :func:`restarts`)."""
        k = self.settings.n_components
        b, n, _ = z.shape
        if mask is None:
            mask = torch.ones(b, n, dtype=torch.bool, device=z.device)
        counts = mask.sum(-1)
        if int(counts.min()) < k:
            raise ValueError(f"fewer demonstrations ({int(counts.min())}) than mixture "
                             f"components ({k})")
        maskf = mask.to(z.dtype)
        if init_resp is not None:
            resp = init_resp * maskf[..., None]
        elif k == 1:
            resp = maskf[..., None]
        else:
            z, maskf, resp, self.n_restarts = restarts(z, maskf, k, n_init, seed, features)
        n_fits = z.shape[0]
        opts = dict(dtype=z.dtype, device=z.device)
        self.register_buffer("z", z, persistent=False)
        self.register_buffer("mask", maskf, persistent=False)
        self.register_buffer("n", maskf.sum(-1), persistent=False)
        if k > 4 and is_hard(resp):
            gmm = hard_m_step(z, resp, self.n, self.settings)
        else:
            gmm = self.settings.m_step(*sufficient_stats(z, resp), self.n, symmetric=False)
        self.register_buffer("log_weights", gmm.log_weights)
        self.register_buffer("means", gmm.means)
        self.register_buffer("covs", gmm.covs)
        self.register_buffer("prev", torch.full((n_fits,), -math.inf, **opts))
        self.register_buffer("active", torch.ones(n_fits, dtype=torch.bool, device=z.device))
        self.register_buffer("history", torch.full((self.settings.max_iter, n_fits), math.nan,
                                                   **opts))
        self.register_buffer("n_iter", torch.zeros((), dtype=torch.long, device=z.device))
        # mean log-likelihood of a fit stopped at a fixed point (NaN: still to be computed)
        self.register_buffer("final", torch.full((n_fits,), math.nan, **opts))
        return self

    def _active(self) -> Tensor:
        return self.active.nonzero()[:, 0]

    @property
    def done(self) -> bool:
        """Every fit has converged, or ``max_iter`` iterations have run."""
        return not bool(self.active.any()) or int(self.n_iter) >= self.settings.max_iter

    def zero_statistics(self) -> Statistics:
        """Statistics of no demos, the start of a sum."""
        a = int(self.active.sum())
        d, (n, r) = self.settings.n_components, self.z.shape[1:]
        opts = dict(dtype=self.z.dtype, device=self.z.device)
        return Statistics(torch.zeros(a, d, **opts), torch.zeros(a, d, r, **opts),
                          torch.zeros(a, d, r, r, **opts), torch.zeros(a, n, **opts),
                          torch.zeros(a, d, r, **opts))

    def _take(self, x: Tensor, idx: Tensor) -> Tensor:
        """Rows ``idx`` of a per-fit buffer (no copy when every fit is active)."""
        return x if len(idx) == x.shape[0] else x[idx]

    def statistics(self, demos: Tensor | None = None, full: bool = True) -> Statistics:
        """E-step of the active fits on the demos ``demos`` (indices; default all), in chunks of
        CHUNK fits so that the (fits, D, r, N) intermediates stay in cache. ``full=False`` leaves
        the second moments to :meth:`update` (see :class:`Statistics`)."""
        if self.done:
            return self.zero_statistics()
        idx = self._active()
        z, mask = self._take(self.z, idx), self._take(self.mask, idx)
        if demos is not None:
            z, mask = z[:, demos], mask[:, demos]
        lw, mu, cov = (self._take(x, idx) for x in (self.log_weights, self.means, self.covs))
        parts = [e_step(z[i:i + CHUNK], mask[i:i + CHUNK],
                        GMM(lw[i:i + CHUNK], mu[i:i + CHUNK], cov[i:i + CHUNK]))
                 for i in range(0, len(idx), CHUNK)]
        resp = torch.cat([p[0] for p in parts]) if len(parts) > 1 else parts[0][0]
        loglik = torch.cat([p[1] for p in parts]) if len(parts) > 1 else parts[0][1]
        if demos is not None:
            full_ll = torch.zeros(len(idx), self.z.shape[1], dtype=loglik.dtype,
                                  device=loglik.device)
            full_ll[:, demos] = loglik
            loglik = full_ll
        nk = resp.sum(1)
        sz = torch.einsum("bnd,bnr->bdr", resp, z)
        sdiag = torch.einsum("bnd,bnr->bdr", resp, z * z)
        if full:
            return Statistics(nk, sz, second_moments(z, resp), loglik, sdiag)
        return Statistics(nk, sz, None, loglik, sdiag, resp, z)

    def update(self, stats: Statistics) -> bool:
        """One EM iteration from the statistics of all demos; True when every fit has converged
        or ``max_iter`` iterations have run. A fit has converged when the relative change of its
        mean log-likelihood is below ``tol`` (no component re-seeded), or at a fixed point: when
        the M-step would return the parameters it started from (mixture weights, means and
        variances, to rounding: see :func:`unchanged`), every later iteration would repeat this
        one, so the fit keeps its parameters, stops and keeps this iteration's log-likelihood as
        its final one (``tol=0`` turns both rules off: exactly ``max_iter`` iterations). One
        component is done after its first iteration."""
        if self.done:
            return True
        idx = self._active()
        z, mask, n = self._take(self.z, idx), self._take(self.mask, idx), self._take(self.n, idx)
        mean_ll = (stats.loglik * mask).sum(-1) / n
        current = self.prev.clone()
        current[idx] = mean_ll
        self.history[int(self.n_iter)] = current
        self.n_iter += 1
        if self.settings.n_components == 1:
            # closed form: the parameters stay those this E-step ran under (no final E-step)
            done = torch.ones_like(idx, dtype=torch.bool)
            self.final[idx] = mean_ll
        else:
            nk, sz = stats.nk, stats.sz
            empty = (nk < EMPTY).any(-1)
            lw, mu, var = diagonal_m_step(nk, sz, stats.sdiag, n, self.settings)
            fixed = (self.settings.tol > 0) & ~empty & \
                unchanged(lw, self._take(self.log_weights, idx)) & \
                unchanged(mu, self._take(self.means, idx)) & \
                unchanged(var, self._take(self.covs, idx).diagonal(dim1=-2, dim2=-1))
            move = (~fixed).nonzero()[:, 0]
            if len(move):
                nk_m, sz_m, szz_m = nk[move], sz[move], stats.second_moments(move)
                if bool(empty[move].any()):
                    nk_m, sz_m, szz_m = reseed_empty(z[move], mask[move], stats.loglik[move],
                                                     nk_m, sz_m, szz_m)
                new = self.settings.m_step(nk_m, sz_m, szz_m, n[move], symmetric=False)
                rows = idx[move]
                if len(rows) == self.means.shape[0]:
                    self.log_weights, self.means, self.covs = \
                        new.log_weights, new.means, new.covs
                else:
                    self.log_weights[rows], self.means[rows], self.covs[rows] = \
                        new.log_weights, new.means, new.covs
            self.final[idx[fixed]] = mean_ll[fixed]
            done = fixed | (converged(mean_ll, self.prev[idx], self.settings.tol) & ~empty)
        self.prev.copy_(current)
        self.active[idx[done]] = False
        return self.done

    def best_log_likelihood(self) -> float:
        """The highest mean log-likelihood over all fits at the last iteration."""
        return float(self.prev.max())

    def run(self, callback: Callable[[int, Tensor], None] | None = None) -> "EMState":
        """Iterate to the end; ``callback(iteration, mean_log_likelihood (B,))`` after each."""
        done = False
        while not done:
            done = self.update(self.statistics(full=False))
            if callback is not None:
                callback(int(self.n_iter), self.prev)
        return self

    def result(self) -> GMM:
        """The final E-step (except for fits stopped at a fixed point, whose last E-step was
        under the final parameters) and, per fit, the restart with the highest log-likelihood."""
        final = self.final.clone()
        todo = final.isnan().nonzero()[:, 0]
        for i in range(0, len(todo), CHUNK):
            rows = todo[i:i + CHUNK]
            _, loglik = e_step(self.z[rows], self.mask[rows],
                               GMM(self.log_weights[rows], self.means[rows], self.covs[rows]))
            final[rows] = (loglik * self.mask[rows]).sum(-1) / self.n[rows]
        b = final.shape[0] // self.n_restarts
        best = best_restart(final.view(b, self.n_restarts)) + \
            torch.arange(b, device=final.device) * self.n_restarts
        n_iter = int(self.n_iter)
        gmm = GMM(self.log_weights, self.means, self.covs, final, self.history[:n_iter],
                  n_iter).select(best)
        gmm.covs = symmetrise(gmm.covs)
        return gmm


def fit_gmm(z: Tensor, mask: Tensor | None, n_components: int, *, n_init: int = 3,
            max_iter: int = 100, tol: float = 1e-6, cov_model: str = "shrunk",
            reg: float = 1e-6, kappa: float = 4.0, seed: int = 0,
            callback: Callable[[int, Tensor], None] | None = None,
            init_resp: Tensor | None = None, init_features: Tensor | None = None) -> GMM:
    """Fit a mixture to each of the B point sets z (B, N, r) (demos with mask False left out):
    :class:`EMState` in a plain loop. See :meth:`EMState.start` for ``n_init``, ``init_resp`` and
    ``init_features``. Returns a GMM with batch B."""
    settings = EMSettings(n_components, cov_model, reg, kappa, tol, max_iter)
    state = EMState(settings).start(z, mask, n_init=n_init, seed=seed, features=init_features,
                                    init_resp=init_resp)
    return state.run(callback).result()
