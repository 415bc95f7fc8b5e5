"""Closed-form Gaussian conditioning in weight space (eqs. 5-7) and the marginal likelihood of an
observation (eq. 10), for the structured weight covariances of this library.

Weight-space Gaussians are stored as

    Sigma = U C U^T + sigma2 (I - U U^T),

with U (P, r) an orthonormal basis of the span of the training weights, C (..., r, r) the
covariance in that span and sigma2 the (small) variance of the directions the demonstrations never
visit. This is exact, not an approximation: every sample covariance of the demonstrations lies in
the span of their (centred) weights, so a regularised covariance S + sigma2 I is exactly of this
form. With r = P (U = I) it is an ordinary dense covariance. Nothing of size P x P is formed.

An observation picks channels ``channels`` (n_c,) at steps with basis rows ``basis_obs``
(n_t, K): it is y = H w + eps, eps ~ N(0, diag(noise)), where H is the H_{t:t'} of eqs. (5)-(7).
The observation index is t-major: entry j = t * n_c + c.
"""
from __future__ import annotations

import copy
import functools
import math
from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor


def cholesky(matrix: Tensor, what: str = "matrix") -> Tensor:
    """Cholesky factor with a dtype-dependent jitter retry; a clear error instead of NaN."""
    chol, info = torch.linalg.cholesky_ex(matrix)
    if bool((info == 0).all()):
        return chol
    eye = torch.eye(matrix.shape[-1], device=matrix.device, dtype=matrix.dtype)
    scale = matrix.diagonal(dim1=-2, dim2=-1).abs().mean(-1)[..., None, None].clamp_min(1e-30)
    jitter = 1e-10 if matrix.dtype == torch.float64 else 1e-5
    for _ in range(6):
        chol, info = torch.linalg.cholesky_ex(matrix + jitter * scale * eye)
        if bool((info == 0).all()):
            return chol
        jitter *= 10
    raise ValueError(f"the {what} is not positive definite, even with jitter; "
                     f"check the measurement noise and the demonstrations for degenerate data")


@dataclass
class ObservationModel:
    """The observation operator H of eq. (5) in structured form."""

    basis_obs: Tensor   # (n_t, K) basis rows of the observed steps
    channels: Tensor    # (n_c,) long, observed channel indices
    noise: Tensor       # (n_c,) measurement noise variance per observed channel
    num_channels: int   # D
    steps: Tensor | None = None   # (n_t,) long: the observed steps (basis_obs = basis[steps])

    def project_traj_factor(self, traj_factor: Tensor) -> Tensor:
        """H U (m, r) read off Psi U (:func:`trajectory_factor`, (D, T, r)): needs ``steps``."""
        a = traj_factor[self.channels[:, None], self.steps[None, :]]        # (n_c, n_t, r)
        return a.transpose(0, 1).reshape(-1, a.shape[-1])

    @property
    def size(self) -> int:
        return self.basis_obs.shape[0] * self.channels.shape[0]

    def project_factor(self, U: Tensor) -> Tensor:
        """H U: (..., m, r) for U (..., P, r)."""
        k = self.basis_obs.shape[1]
        u = U.reshape(*U.shape[:-2], self.num_channels, k, U.shape[-1])
        u = u[..., self.channels, :, :]                                  # (..., n_c, K, r)
        return torch.einsum("tk,...ckr->...tcr", self.basis_obs, u).reshape(
            *U.shape[:-2], self.size, U.shape[-1])

    def project_mean(self, mean: Tensor) -> Tensor:
        """H mu: (..., m) for mu (..., P)."""
        k = self.basis_obs.shape[1]
        mu = mean.reshape(*mean.shape[:-1], self.num_channels, k)[..., self.channels, :]
        return torch.einsum("tk,...ck->...tc", self.basis_obs, mu).reshape(*mean.shape[:-1], -1)

    def gram(self) -> Tensor:
        """H H^T: (m, m); channels are independent, so it is kron(Phi_o Phi_o^T, I)."""
        eye = torch.eye(self.channels.shape[0], device=self.basis_obs.device,
                        dtype=self.basis_obs.dtype)
        return torch.kron(self.basis_obs @ self.basis_obs.T, eye)

    def transpose_dense(self) -> Tensor:
        """H^T: (P, m), dense but only (P x m)."""
        n_t, k = self.basis_obs.shape
        n_c = self.channels.shape[0]
        ht = torch.zeros(self.num_channels, k, n_t, n_c, device=self.basis_obs.device,
                         dtype=self.basis_obs.dtype)
        cols = torch.arange(n_c, device=self.basis_obs.device)
        ht[self.channels, :, :, cols] = self.basis_obs.T[None].expand(n_c, k, n_t)
        return ht.reshape(self.num_channels * k, n_t * n_c)

    def noise_diag(self) -> Tensor:
        return self.noise.repeat(self.basis_obs.shape[0])

    @property
    def traj_size(self) -> int:
        return self.size

    @property
    def rows_basis(self) -> Tensor:
        """The basis row (m, K) of every observed value (t-major)."""
        n_c = self.channels.shape[0]
        return self.basis_obs[:, None, :].expand(-1, n_c, -1).reshape(-1, self.basis_obs.shape[1])

    @property
    def rows_channel(self) -> Tensor:
        """The channel (m,) of every observed value (t-major)."""
        return self.channels.repeat(self.basis_obs.shape[0])

    @property
    def occurrence(self) -> Tensor:
        """Of every observed value (m,), how many values of its channel come before it."""
        return torch.arange(self.basis_obs.shape[0], device=self.channels.device
                            ).repeat_interleave(self.channels.shape[0])

    def transpose_apply(self, v: Tensor) -> Tensor:
        """H^T v: (..., P) for v (..., m), without forming H."""
        n_t, k = self.basis_obs.shape
        n_c = self.channels.shape[0]
        part = torch.einsum("tk,...tc->...ck", self.basis_obs,
                            v.reshape(*v.shape[:-1], n_t, n_c))            # (..., n_c, K)
        out = v.new_zeros(*v.shape[:-1], self.num_channels, k)
        out = out.index_add(-2, self.channels, part)
        return out.reshape(*v.shape[:-1], self.num_channels * k)


class StackedObservation:
    """The observation operator H of eq. (5) for observations of several kinds at once: channel
    groups each at its own steps, and entries of a context appended to the weight vector.

    ``blocks``: [(basis_obs (n_t, K), channels (n_c,) long, noise (n_c,))], one per observed
    group, each observed at its own steps; ``context_index`` (n_x,) long: observed context
    entries (indices into the c context values that follow the P = D K trajectory weights),
    ``context_noise`` (n_x,) their measurement variance. The weight vector is (P + c,) with
    c = ``context_size``. The observation index runs over the blocks in order (each t-major:
    entry j = t * n_c + c within its block), then the context entries. The same duck type as
    :class:`ObservationModel`: a trajectory row j is the basis row ``rows_basis[j]`` (K,) on
    the weights of channel ``rows_channel[j]``, a context row selects one weight entry.
    """

    def __init__(self, blocks: list, num_channels: int, num_basis: int,
                 context_index: Tensor | None = None, context_noise: Tensor | None = None,
                 context_size: int = 0, steps: list | None = None):
        self.blocks = blocks
        self.steps = steps        # [(n_t,) long] per block: basis_obs = basis[steps], or None
        self.num_channels, self.num_basis, self.context_size = num_channels, num_basis, context_size
        ref = blocks[0][0] if blocks else context_noise
        if ref is None:
            raise ValueError("nothing observed")
        opts = dict(dtype=ref.dtype, device=ref.device)
        self.context_index = context_index if context_index is not None else \
            torch.zeros(0, dtype=torch.long, device=ref.device)
        self.context_noise = context_noise if context_noise is not None else \
            torch.zeros(0, **opts)
        rb, rc, noise = [], [], []
        for basis_obs, ch, nz in blocks:
            n_t, n_c = basis_obs.shape[0], ch.shape[0]
            if n_t == 1:
                rb.append(basis_obs.expand(n_c, -1))
                rc.append(ch)
                noise.append(nz)
                continue
            rb.append(basis_obs[:, None, :].expand(n_t, n_c, -1).reshape(n_t * n_c, -1))
            rc.append(ch[None, :].expand(n_t, n_c).reshape(-1))
            noise.append(nz.repeat(n_t))
        self.rows_basis = torch.cat(rb) if rb else torch.zeros(0, num_basis, **opts)
        self.rows_channel = torch.cat(rc) if rc else torch.zeros(0, dtype=torch.long,
                                                                  device=ref.device)
        self._noise = torch.cat(noise + [self.context_noise])
        self.traj_size = self.rows_channel.shape[0]
        self.size = self.traj_size + self.context_index.shape[0]
        if self.size == 0:
            raise ValueError("nothing observed")

    def project_factor(self, U: Tensor) -> Tensor:
        """H U: (..., m, r) for U (..., P + c, r)."""
        k, p = self.num_basis, self.num_channels * self.num_basis
        u = U[..., :p, :].reshape(*U.shape[:-2], self.num_channels, k, U.shape[-1])
        out = (self.rows_basis[:, None, :] @ u[..., self.rows_channel, :, :])[..., 0, :]
        if self.context_index.numel():
            out = torch.cat([out, U[..., p + self.context_index, :]], -2)
        return out

    def project_traj_factor(self, traj_factor: Tensor, factor: Tensor) -> Tensor:
        """H U (m, r) read off Psi U (:func:`trajectory_factor`, (D, T, r)) and the context
        rows of U (P + c, r): needs ``steps``."""
        parts = []
        for (_, ch, _), st in zip(self.blocks, self.steps):
            a = traj_factor[ch[:, None], st[None, :]]                        # (n_c, n_t, r)
            parts.append(a.transpose(0, 1).reshape(-1, a.shape[-1]))
        if self.context_index.numel():
            parts.append(factor[self.num_channels * self.num_basis + self.context_index])
        return torch.cat(parts) if len(parts) > 1 else parts[0]

    def project_mean(self, mean: Tensor) -> Tensor:
        """H mu: (..., m) for mu (..., P + c)."""
        k, p = self.num_basis, self.num_channels * self.num_basis
        mu = mean[..., :p].reshape(*mean.shape[:-1], self.num_channels, k)
        out = (mu[..., self.rows_channel, :] * self.rows_basis).sum(-1)
        if self.context_index.numel():
            out = torch.cat([out, mean[..., p + self.context_index]], -1)
        return out

    def gram(self) -> Tensor:
        """H H^T: (m, m). Trajectory rows: basis rows' inner product where the channels agree;
        context rows: the identity (each entry is observed once); no cross terms."""
        rb, rc = self.rows_basis, self.rows_channel
        g = torch.zeros(self.size, self.size, dtype=rb.dtype, device=rb.device)
        g[:self.traj_size, :self.traj_size] = (rb @ rb.T) * (rc[:, None] == rc[None, :])
        if self.context_index.numel():
            same = self.context_index[:, None] == self.context_index[None, :]
            g[self.traj_size:, self.traj_size:] = same.to(g.dtype)
        return g

    def transpose_dense(self) -> Tensor:
        """H^T: (P + c, m), dense but only ((P + c) x m)."""
        k, p = self.num_basis, self.num_channels * self.num_basis
        rb, rc = self.rows_basis, self.rows_channel
        ht = torch.zeros(p + self.context_size, self.size, dtype=rb.dtype, device=rb.device)
        cols = torch.arange(self.traj_size, device=rb.device)
        rows = rc[:, None] * k + torch.arange(k, device=rb.device)[None, :]       # (m_traj, K)
        ht[rows, cols[:, None]] = rb
        n_x = self.context_index.shape[0]
        if n_x:
            ht[p + self.context_index, self.traj_size + torch.arange(n_x, device=rb.device)] = 1
        return ht

    def noise_diag(self) -> Tensor:
        return self._noise

    @property
    def occurrence(self) -> Tensor:
        """Of every trajectory value (m_traj,), how many values of its channel come before it."""
        ch = self.rows_channel
        order = torch.argsort(ch, stable=True)
        ranked = ch[order]
        first = torch.searchsorted(ranked, ranked)
        out = torch.empty_like(ch)
        out[order] = torch.arange(ch.shape[0], device=ch.device) - first
        return out

    def transpose_apply(self, v: Tensor) -> Tensor:
        """H^T v: (..., P + c) for v (..., m), without forming H."""
        k, p = self.num_basis, self.num_channels * self.num_basis
        part = v[..., :self.traj_size, None] * self.rows_basis                # (..., m_traj, K)
        out = v.new_zeros(*v.shape[:-1], self.num_channels, k)
        out = out.index_add(-2, self.rows_channel, part).reshape(*v.shape[:-1], p)
        ctx = v.new_zeros(*v.shape[:-1], self.context_size)
        if self.context_index.numel():
            ctx = ctx.index_add(-1, self.context_index, v[..., self.traj_size:])
        return torch.cat([out, ctx], -1) if self.context_size else out

    def dense(self) -> Tensor:
        """H (m, P + c), dense: for tests and inspection."""
        return self.transpose_dense().T


@dataclass
class Conditioned:
    """What conditioning one weight Gaussian on one observation layout yields.

    Every field has the prior's batch shape in front (e.g. one entry per mixture component).
    """

    cross: Tensor        # Sigma H^T            (..., P, m)
    chol: Tensor         # chol(H Sigma H^T + Sigma_y*)  (..., m, m)
    prior_obs_mean: Tensor  # H mu             (..., m)


def innovation_cholesky(hu: Tensor, c_hut: Tensor, sigma2: Tensor | float,
                        obs: ObservationModel) -> Tensor:
    """chol(H Sigma H^T + Sigma_y*) of eqs. (7) and (10), from H U (..., m, r) and C (H U)^T
    (..., r, m): H Sigma H^T = (HU) C (HU)^T + sigma2 (H H^T - (HU)(HU)^T); ``sigma2``
    broadcasts with (..., m, m)."""
    hsh = hu @ c_hut + sigma2 * (obs.gram() - hu @ hu.transpose(-1, -2))
    innov_cov = hsh + torch.diag_embed(obs.noise_diag())
    return cholesky(0.5 * (innov_cov + innov_cov.transpose(-1, -2)),
                    "innovation covariance H Sigma H^T + Sigma_y*")


def mahalanobis2(moments: Conditioned, y: Tensor) -> Tensor:
    """Squared Mahalanobis distance (y - H mu)^T (H Sigma H^T + Sigma_y*)^-1 (y - H mu) of an
    observation under the prior predictive (a triangular solve); chi-square with m degrees of
    freedom when y comes from the model."""
    innov = y - moments.prior_obs_mean
    white = torch.linalg.solve_triangular(moments.chol, innov[..., None], upper=False)[..., 0]
    return (white ** 2).sum(-1)


def log_marginal(moments: Conditioned, y: Tensor, maha2: Tensor | None = None) -> Tensor:
    """log N(y | H mu, H Sigma H^T + Sigma_y*) of eq. (10); y (..., m) broadcasts with the prior.
    ``maha2``: :func:`mahalanobis2`, if already computed."""
    if maha2 is None:
        maha2 = mahalanobis2(moments, y)
    m = y.shape[-1]
    logdet = moments.chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)
    return -0.5 * maha2 - logdet - 0.5 * m * math.log(2 * math.pi)


@functools.lru_cache(maxsize=256)
def chi2_quantile(p: float, dof: int) -> float:
    """The p-quantile of the chi-square distribution with ``dof`` degrees of freedom, by
    bisection on its CDF P(dof / 2, x / 2) (torch.special.gammainc), to 1e-12 relative
    (memoised: a pure function of its arguments)."""
    if not 0 < p < 1 or dof < 1:
        raise ValueError(f"chi2_quantile needs 0 < p < 1 and dof >= 1, got {p}, {dof}")
    a = torch.tensor(dof / 2, dtype=torch.float64)
    cdf = lambda x: float(torch.special.gammainc(a, torch.tensor(x / 2, dtype=torch.float64)))  # noqa: E731
    lo, hi = 0.0, float(dof) + 10.0
    while cdf(hi) < p:
        hi *= 2
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if cdf(mid) < p else (lo, mid)
        if hi - lo <= 1e-12 * hi:
            break
    return 0.5 * (lo + hi)


def posterior_mean(mean: Tensor, moments: Conditioned, y: Tensor) -> Tensor:
    """mu_new = mu + Sigma H^T (H Sigma H^T + Sigma_y*)^-1 (y - H mu), eq. (7)."""
    innov = (y - moments.prior_obs_mean)[..., None]
    gain_innov = torch.cholesky_solve(innov, moments.chol)          # (..., m, 1)
    return mean + (moments.cross @ gain_innov)[..., 0]


def posterior_covariance(U: Tensor, C: Tensor, sigma2: Tensor | float,
                         moments: Conditioned) -> Tensor:
    """Dense Sigma_new = Sigma - Sigma H^T S^-1 H Sigma (eq. 7): (..., P, P). For inspection only."""
    p = U.shape[0]
    eye = torch.eye(p, device=U.device, dtype=U.dtype)
    prior = U @ C @ U.T + sigma2 * (eye - U @ U.T)
    half = torch.linalg.solve_triangular(moments.chol, moments.cross.transpose(-1, -2),
                                         upper=False)
    return prior - half.transpose(-1, -2) @ half


def trajectory_prior_variance(basis: Tensor, U: Tensor, C: Tensor, sigma2: Tensor | float,
                              num_channels: int, traj_columns: Tensor | None = None) -> Tensor:
    """Per-step variance diag(Psi_t Sigma Psi_t^T) of every channel (eq. 3, without Sigma_y).

    basis (T, K), U (P, r), C (..., r, r) -> (..., T, D). ``traj_columns``: (Psi U)^T (r, D, T)
    of :func:`trajectory_columns` when the caller already has it (the same values).
    """
    a = trajectory_columns(basis, U, num_channels) if traj_columns is None else traj_columns
    r, d, t = a.shape
    cols = a.reshape(r, d * t)
    eye = torch.eye(C.shape[-1], device=C.device, dtype=C.dtype)
    core = (C - sigma2 * eye).reshape(-1, *C.shape[-2:])                      # (n, r, r)
    var = torch.stack([column_quadratic(cols, c).reshape(d, t).T for c in core])  # (n, T, D)
    var = var.reshape(*C.shape[:-2], *var.shape[-2:])
    return var + sigma2 * (basis ** 2).sum(-1)[:, None]


def trajectory_variance_reduction(basis: Tensor, moments: Conditioned, num_channels: int
                                  ) -> Tensor:
    """diag(Psi_t Sigma H^T S^-1 H Sigma Psi_t^T): what conditioning removes, (..., T, D).

    The cross covariance is whitened first (L^-1 H Sigma, only m x P), then one matrix product
    with the shared basis gives every channel at every step.
    """
    q = whitened_trajectories(basis, moments, num_channels)                  # (..., m, D, T)
    return (q ** 2).sum(-3).transpose(-1, -2)


def whitened_trajectories(basis: Tensor, moments: Conditioned, num_channels: int) -> Tensor:
    """L^-1 H Sigma Psi^T per channel and step, (..., m, D, T): the rows whose inner products
    are what conditioning removes from the trajectory covariance (any two channels, one step).
    Only the first D K rows of ``moments.cross`` (the trajectory weights) are used."""
    k = basis.shape[1]
    cross = moments.cross
    if cross.shape[-2] != num_channels * k:
        cross = cross[..., :num_channels * k, :]
    white = torch.linalg.solve_triangular(moments.chol, cross.transpose(-1, -2),
                                          upper=False)                      # (..., m, P)
    return white.reshape(*white.shape[:-1], num_channels, k) @ basis.T         # (..., m, D, T)


def row_quadratic(rows: Tensor, q: Tensor, square: bool = False) -> Tensor:
    """diag(X Q X^T) (n,) for rows X (n, r) and Q (r, r); with ``square``, diag(X Q Q^T X^T)
    for Q (r, m). In blocks of rows whose products stay in cache, into reused buffers.
    (:func:`column_quadratic` computes the same from X's columns, faster for a square Q.)"""
    n, r = rows.shape
    out = rows.new_empty(n)
    step = max(64, (1 << 16) // max(r, 1))
    prod, sq = rows.new_empty(min(step, n), q.shape[1]), rows.new_empty(min(step, n), q.shape[1])
    for lo in range(0, n, step):
        x = rows[lo:lo + step]
        k = x.shape[0]
        y = torch.mm(x, q, out=prod[:k])
        torch.mul(y, y if square else x, out=sq[:k])
        torch.sum(sq[:k], -1, out=out[lo:lo + k])
    return out


def column_quadratic(cols: Tensor, q: Tensor, square: bool = False) -> Tensor:
    """:func:`row_quadratic` of X = cols^T from its columns cols (r, n): Q^T X^T in blocks of
    columns whose products stay in cache, the quadratic forms then sums down the columns. For a
    square Q a third faster than from the rows at r ~ 60 and as fast at r = 256 (CPU, float64);
    for a narrow Q (r, m), m << r, the rows' products are as fast or faster."""
    r, n = cols.shape
    qt = q.mT
    out = cols.new_empty(n)
    step = max(64, (1 << 15) // max(r, 1))
    prod, sq = cols.new_empty(q.shape[1], min(step, n)), cols.new_empty(q.shape[1], min(step, n))
    for lo in range(0, n, step):
        x = cols[:, lo:lo + step]
        k = x.shape[1]
        y = torch.mm(qt, x, out=prod[:, :k])
        torch.mul(y, y if square else x, out=sq[:, :k])
        torch.sum(sq[:, :k], 0, out=out[lo:lo + k])
    return out


def trajectory_factor(basis: Tensor, factor: Tensor, num_channels: int) -> Tensor:
    """Psi U per channel: (D, T, r) for the basis (T, K) and the span's trajectory rows
    U (D K, r) (the (T D) x r matrix the per-step variances are quadratic forms of)."""
    k = basis.shape[1]
    return torch.einsum("tk,dkr->dtr", basis, factor.reshape(num_channels, k, -1)).contiguous()


def trajectory_columns(basis: Tensor, factor: Tensor, num_channels: int) -> Tensor:
    """(Psi U)^T as columns (r, D, T): :func:`trajectory_factor` transposed and contiguous, the
    layout of :func:`column_quadratic`."""
    return trajectory_columns_of(trajectory_factor(basis, factor, num_channels))


def trajectory_columns_of(traj_factor: Tensor) -> Tensor:
    """:func:`trajectory_columns` from :func:`trajectory_factor`'s (D, T, r)."""
    return traj_factor.permute(2, 0, 1).contiguous()


class MixtureConditioning:
    """Every component of a weight-space mixture conditioned on observations (eqs. 7 and 10).

    The mixture has components d with weights ``log_weights`` (*b, C), means ``means``
    (*b, C, P) and covariances U ``covs`` U^T + sigma2 (I - U U^T), ``covs`` (*b, C, r, r). Either
    one mixture (``*b`` empty) is conditioned on each of the n rows of ``y`` (n, m), or a batch
    of mixtures (``*b`` = (n,), e.g. cross-validation folds) each on its own row of ``y``. A batch
    of mixtures may share one span (``factor`` (P, r), ``sigma2`` ()) or each have its own
    (``factor`` (n, P, r), ``sigma2`` (n,)), as the folds of a true leave-one-out do.

    Computed at once: ``log_marginal`` (n, C), log p(y | d) of eq. (10); ``mahalanobis2``
    (n, C), the squared Mahalanobis distance of y under each component's predictive
    N(H mu_d, H Sigma_d H^T + Sigma_y*); ``probs`` (n, C), p(d | y); and ``component`` (n,), the
    most probable component d*. Everything else is formed on demand and in the span, where
    Sigma H^T = U (C - sigma2 I) (H U)^T + sigma2 H^T: the posterior weight means
    (:meth:`posterior_mean`, :meth:`weights_mean`: mu + U (inner alpha) + sigma2 H^T alpha with
    alpha = S^-1 (y - H mu), never the P x m gain), the per-step variance reduction
    (:meth:`variance_reduction`, in the K x K blocks of the channels) and, for inspection and
    sampling, the dense Sigma H^T (:meth:`moments`, P x m per component).
    """

    def __init__(self, means: Tensor, covs: Tensor, log_weights: Tensor, factor: Tensor,
                 sigma2: Tensor, obs: ObservationModel, y: Tensor,
                 traj_factor: Tensor | None = None):
        self.means, self.factor, self.obs, self.y = means, factor, obs, y
        self.batched = means.ndim == 3
        self.own_span = factor.ndim == 3
        if self.own_span and not self.batched:
            raise ValueError("a factor per mixture (n, P, r) needs a batch of mixtures")
        sigma2 = torch.as_tensor(sigma2, dtype=means.dtype, device=means.device)
        self.sigma2 = sigma2
        s2 = sigma2.reshape(-1, 1, 1, 1) if self.own_span else sigma2      # broadcasts (n, C, ., .)
        if traj_factor is not None and getattr(obs, "steps", None) is not None \
                and not self.own_span:      # H U read off Psi U (D, T, r), no product
            hu = obs.project_traj_factor(traj_factor) if isinstance(obs, ObservationModel) \
                else obs.project_traj_factor(traj_factor, factor)
        else:
            hu = obs.project_factor(factor)                                  # ([n], m, r)
        hu_c = hu[:, None] if self.own_span else hu                          # ([n, 1], m, r)
        c_hut = covs @ hu_c.transpose(-1, -2)                                # (*b, C, r, m)
        self.chol = innovation_cholesky(hu_c, c_hut, s2, obs)                # (*b, C, m, m)
        self.half_logdet = self.chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)  # (*b, C)
        self.prior_obs = obs.project_mean(means)                             # (*b, C, m)
        self.log_weights = log_weights
        # Sigma H^T = U (C - sigma2 I) (H U)^T + sigma2 H^T
        self.inner = c_hut - s2 * hu_c.transpose(-1, -2)                     # (*b, C, r, m)
        self._ht = None
        self._moments: dict[int, Conditioned] = {}
        self._reductions: dict[int, Tensor] = {}
        self._shared: dict = {}
        if y is not None:
            self._targets(y)

    def with_targets(self, y: Tensor) -> "MixtureConditioning":
        """The same prior and observation operator conditioned on other targets y (n, m):
        everything that does not depend on y (factorisations, H mu, the dense moments once
        formed) is shared."""
        new = copy.copy(self)
        new._targets(y)
        return new

    def _targets(self, y: Tensor) -> None:
        self.y = y
        innov = y[:, None, :] - self.prior_obs                               # (n, C, m)
        if self.batched:
            white = torch.linalg.solve_triangular(self.chol, innov[..., None], upper=False)
            maha2 = (white[..., 0] ** 2).sum(-1)
        else:   # one solve per component for all n targets
            white = torch.linalg.solve_triangular(self.chol, innov.permute(1, 2, 0),
                                                  upper=False)             # (C, m, n)
            maha2 = (white ** 2).sum(-2).T
        self.mahalanobis2 = maha2                                            # (n, C)
        self.log_marginal = -0.5 * maha2 - self.half_logdet - \
            0.5 * y.shape[-1] * math.log(2 * math.pi)
        self.probs = torch.softmax(self.log_marginal + self.log_weights, -1)
        self.component = self.probs.argmax(-1)

    def shared(self, key, make):
        """``make()`` kept with this prepared conditioning under ``key``: for a caller's
        quantities that do not depend on the targets y (shared by :meth:`with_targets`, like
        the variance reductions)."""
        if key not in self._shared:
            self._shared[key] = make()
        return self._shared[key]

    @property
    def ht(self) -> Tensor:
        """H^T (P, m), dense: formed on first use (only :meth:`moments` needs it)."""
        if self._ht is None:
            self._ht = self.obs.transpose_dense()
        return self._ht

    def _index(self, component: int, rows: Tensor):
        return (rows, component) if self.batched else component

    def moments(self, component: int, rows: Tensor | None = None) -> Conditioned:
        """Sigma H^T, chol(H Sigma H^T + Sigma_y*) and H mu of one component (of the mixtures
        of ``rows`` when batched). Dense (P x m): for sampling and the dense covariance."""
        if not self.batched and component in self._moments:
            return self._moments[component]
        i = self._index(component, rows)
        if self.own_span:
            cross = self.factor[rows] @ self.inner[i] + \
                self.sigma2[rows, None, None] * self.ht
        else:
            cross = self.factor @ self.inner[i] + self.sigma2 * self.ht
        out = Conditioned(cross, self.chol[i], self.prior_obs[i])
        if not self.batched:       # one mixture: the same for every row, formed once
            self._moments[component] = out
        return out

    def posterior_mean(self, component: int, rows: Tensor) -> Tensor:
        """mu_new of eq. (7) of ``component`` for the observations ``rows``: (len(rows), P),
        as mu + U (inner alpha) + sigma2 H^T alpha, alpha = S^-1 (y - H mu)."""
        i = self._index(component, rows)
        chol, inner = self.chol[i], self.inner[i]
        innov = self.y[rows] - self.prior_obs[i]                              # (n, m)
        if self.batched:
            alpha = torch.cholesky_solve(innov[..., None], chol)[..., 0]        # (n, m)
            span = (inner @ alpha[..., None])[..., 0]                         # (n, r)
            factor = self.factor[rows] if self.own_span else self.factor
            inside = (factor @ span[..., None])[..., 0] if self.own_span else span @ factor.T
            s2 = self.sigma2[rows, None] if self.own_span else self.sigma2
        else:
            alpha = torch.cholesky_solve(innov.T, chol).T                     # (n, m)
            inside = (alpha @ inner.T) @ self.factor.T
            s2 = self.sigma2
        return self.means[i] + inside + s2 * self.obs.transpose_apply(alpha)

    def variance_reduction(self, component: int, basis: Tensor, traj_factor: Tensor,
                           traj_columns: Callable[[], Tensor] | None = None) -> Tensor:
        """diag(Psi_t Sigma H^T S^-1 H Sigma Psi_t^T) of every channel and step (T, D): what
        conditioning removes from the prior trajectory variance of ``component`` (one mixture;
        the same for every row of y). ``traj_factor`` (D, T, r): :func:`trajectory_factor` of
        the span (formed once per fitted model); ``traj_columns``: a function giving its
        :func:`trajectory_columns` (used when more values are observed than the span has
        directions, where the columns' products are faster). With A_d = Phi U_d (T, r) and
        F_j = Phi b_j the basis of observed value j (channel c_j) over the steps,
        Psi_d Sigma H^T = A_d inner + sigma2 [F_j if c_j = d], so

            reduction_d = diag(A_d Q A_d^T) + 2 sigma2 sum_{c_j = d} (A_d z_j) * F_j
                          + sigma2^2 sum_{c_j = c_j' = d} (S^-1)_jj' F_j * F_j',

        Q = inner S^-1 inner^T (r x r), z_j the columns of inner S^-1. Nothing of size P x m or
        P x P is formed; the cost is that of T D r min(r, m)."""
        if self.batched:
            raise ValueError("variance_reduction is for one mixture (not a batch of mixtures)")
        if component not in self._reductions:     # independent of y: shared by with_targets
            self._reductions[component] = self._variance_reduction(
                component, basis, traj_factor, traj_columns)
        return self._reductions[component]

    def _variance_reduction(self, component: int, basis: Tensor, traj_factor: Tensor,
                            traj_columns: Callable[[], Tensor] | None = None) -> Tensor:
        chol, inner = self.chol[component], self.inner[component]
        white = torch.linalg.solve_triangular(chol, inner.T, upper=False)    # L^-1 inner^T (m, r)
        d, t, r = traj_factor.shape
        if white.shape[0] < r:                # fewer observed values than span directions
            red = row_quadratic(traj_factor.reshape(d * t, r), white.T, square=True)
        else:
            cols = trajectory_columns_of(traj_factor) if traj_columns is None else traj_columns()
            red = column_quadratic(cols.reshape(r, d * t), white.T @ white)
        red = red.reshape(d, t).T                                            # (T, D)
        obs = self.obs
        m_traj = obs.traj_size
        if m_traj:
            s2 = self.sigma2
            ch = obs.rows_channel                                            # (m_t,)
            f = basis @ obs.rows_basis.T                                     # F (T, m_t)
            z = torch.linalg.solve_triangular(chol.T, white, upper=True)[:m_traj]  # (m_t, r)
            k = basis.shape[1]
            u = self.factor[:d * k].reshape(d, k, r)
            occ = obs.occurrence                          # j's rank among its channel's values
            n_max = int(occ.max()) + 1
            if 2 * m_traj < d * n_max:                    # few channels: gather their U_d
                uz = (u[ch] @ z[:, :, None])[..., 0]                         # U_{c_j} z_j (m_t, K)
            else:                                         # most channels: one product with U
                zc = z.new_zeros(d, n_max, r)
                zc[ch, occ] = z
                uz = (u @ zc.transpose(1, 2))[ch, :, occ]
            az = basis @ uz.T                                                # A_{c_j} z_j (T, m_t)
            # the entries of S^-1 between values of one channel (by the Cholesky factor)
            s_inv = torch.cholesky_inverse(chol)[:m_traj, :m_traj]
            if n_max == 1:                                # every channel observed once
                g = f * s_inv.diagonal()
            else:
                g = f @ (s_inv * (ch[:, None] == ch[None, :]))               # (T, m_t)
            per_value = 2 * s2 * az * f + s2 * s2 * g * f                    # (T, m_t)
            red = red.index_add(1, ch, per_value)
        return red

    def weights_mean(self) -> Tensor:
        """Posterior weight mean (n, P) of every observation on its component d*."""
        comps = sorted(set(self.component.tolist()))
        if len(comps) == 1:
            return self.posterior_mean(comps[0], torch.arange(self.y.shape[0],
                                                              device=self.y.device))
        out = self.means.new_empty(self.y.shape[0], self.means.shape[-1])
        for c in comps:
            rows = (self.component == c).nonzero()[:, 0]
            out[rows] = self.posterior_mean(c, rows)
        return out
