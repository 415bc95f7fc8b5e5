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

import math
from dataclasses import dataclass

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


class StackedObservation:
    """The observation operator H of eq. (5) for observations of several kinds at once: channel
    groups each at its own steps, and entries of a context appended to the weight vector.

    ``blocks``: [(basis_obs (n_t, K), channels (n_c,) long, noise (n_c,))], one per observed
    group, each observed at its own steps; ``context_index`` (n_x,) long: observed context
    entries (indices into the c context values that follow the P = D K trajectory weights),
    ``context_noise`` (n_x,) their measurement variance. The weight vector is (P + c,) with
    c = ``context_size``. The observation index runs over the blocks in order (each t-major:
    entry j = t * n_c + c within its block), then the context entries. The same duck type as
    :class:`ObservationModel`.
    """

    def __init__(self, blocks: list, num_channels: int, num_basis: int,
                 context_index: Tensor | None = None, context_noise: Tensor | None = None,
                 context_size: int = 0):
        self.blocks = blocks
        self.num_channels, self.num_basis, self.context_size = num_channels, num_basis, context_size
        ref = blocks[0][0] if blocks else context_noise
        self.context_index = context_index if context_index is not None else \
            torch.zeros(0, dtype=torch.long, device=ref.device)
        self.context_noise = context_noise if context_noise is not None else \
            torch.zeros(0, dtype=ref.dtype, device=ref.device)
        self.traj_size = sum(b.shape[0] * ch.shape[0] for b, ch, _ in blocks)
        self.size = self.traj_size + self.context_index.shape[0]
        if self.size == 0:
            raise ValueError("nothing observed")

    def _rows(self) -> tuple[Tensor, Tensor]:
        """Basis row (m_traj, K) and channel (m_traj,) of every trajectory observation."""
        rb, rc = [], []
        for basis_obs, ch, _ in self.blocks:
            n_t, n_c = basis_obs.shape[0], ch.shape[0]
            rb.append(basis_obs[:, None, :].expand(n_t, n_c, -1).reshape(n_t * n_c, -1))
            rc.append(ch[None, :].expand(n_t, n_c).reshape(-1))
        return torch.cat(rb), torch.cat(rc)

    def project_factor(self, U: Tensor) -> Tensor:
        """H U: (..., m, r) for U (..., P + c, r)."""
        k, p = self.num_basis, self.num_channels * self.num_basis
        u = U[..., :p, :].reshape(*U.shape[:-2], self.num_channels, k, U.shape[-1])
        parts = [torch.einsum("tk,...ckr->...tcr", b, u[..., ch, :, :]).reshape(
            *U.shape[:-2], b.shape[0] * ch.shape[0], U.shape[-1]) for b, ch, _ in self.blocks]
        if self.context_index.numel():
            parts.append(U[..., p + self.context_index, :])
        return torch.cat(parts, -2)

    def project_mean(self, mean: Tensor) -> Tensor:
        """H mu: (..., m) for mu (..., P + c)."""
        k, p = self.num_basis, self.num_channels * self.num_basis
        mu = mean[..., :p].reshape(*mean.shape[:-1], self.num_channels, k)
        parts = [torch.einsum("tk,...ck->...tc", b, mu[..., ch, :]).reshape(*mean.shape[:-1], -1)
                 for b, ch, _ in self.blocks]
        if self.context_index.numel():
            parts.append(mean[..., p + self.context_index])
        return torch.cat(parts, -1)

    def gram(self) -> Tensor:
        """H H^T: (m, m). Trajectory rows: basis rows' inner product where the channels agree;
        context rows: the identity (each entry is observed once); no cross terms."""
        ref = self.blocks[0][0] if self.blocks else self.context_noise
        g = torch.zeros(self.size, self.size, dtype=ref.dtype, device=ref.device)
        if self.blocks:
            rb, rc = self._rows()
            g[:self.traj_size, :self.traj_size] = (rb @ rb.T) * (rc[:, None] == rc[None, :])
        n_x = self.context_index.shape[0]
        if n_x:
            same = self.context_index[:, None] == self.context_index[None, :]
            g[self.traj_size:, self.traj_size:] = same.to(g.dtype)
        return g

    def transpose_dense(self) -> Tensor:
        """H^T: (P + c, m), dense but only ((P + c) x m)."""
        k, p = self.num_basis, self.num_channels * self.num_basis
        ref = self.blocks[0][0] if self.blocks else self.context_noise
        ht = torch.zeros(p + self.context_size, self.size, dtype=ref.dtype, device=ref.device)
        if self.blocks:
            rb, rc = self._rows()
            cols = torch.arange(self.traj_size, device=ref.device)
            rows = rc[:, None] * k + torch.arange(k, device=ref.device)[None, :]   # (m_traj, K)
            ht[rows, cols[:, None]] = rb
        n_x = self.context_index.shape[0]
        if n_x:
            ht[p + self.context_index, self.traj_size + torch.arange(n_x, device=ref.device)] = 1
        return ht

    def noise_diag(self) -> Tensor:
        parts = [noise.repeat(b.shape[0]) for b, _, noise in self.blocks]
        parts.append(self.context_noise)
        return torch.cat(parts)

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


def chi2_quantile(p: float, dof: int) -> float:
    """The p-quantile of the chi-square distribution with ``dof`` degrees of freedom, by
    bisection on its CDF P(dof / 2, x / 2) (torch.special.gammainc), to 1e-12 relative."""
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
                              num_channels: int) -> Tensor:
    """Per-step variance diag(Psi_t Sigma Psi_t^T) of every channel (eq. 3, without Sigma_y).

    basis (T, K), U (P, r), C (..., r, r) -> (..., T, D).
    """
    k = basis.shape[1]
    a = torch.einsum("tk,dkr->dtr", basis, U.reshape(num_channels, k, -1))   # (D, T, r)
    eye = torch.eye(C.shape[-1], device=C.device, dtype=C.dtype)
    core = (C - sigma2 * eye).reshape(-1, *C.shape[-2:])                      # (n, r, r)
    # one component at a time: the (D, T, r) product is the largest intermediate
    var = torch.stack([((a @ c) * a).sum(-1).T for c in core])                # (n, T, D)
    var = var.reshape(*C.shape[:-2], *var.shape[-2:])
    return var + sigma2 * (basis ** 2).sum(-1)[:, None]


def trajectory_variance_reduction(basis: Tensor, moments: Conditioned, num_channels: int
                                  ) -> Tensor:
    """diag(Psi_t Sigma H^T S^-1 H Sigma Psi_t^T): what conditioning removes, (..., T, D).

    The cross covariance is whitened first (L^-1 H Sigma, only m x P), then one matrix product
    with the shared basis gives every channel at every step.
    """
    k = basis.shape[1]
    white = torch.linalg.solve_triangular(moments.chol, moments.cross.transpose(-1, -2),
                                          upper=False)                      # (..., m, P)
    q = white.reshape(*white.shape[:-1], num_channels, k) @ basis.T            # (..., m, D, T)
    return (q ** 2).sum(-3).transpose(-1, -2)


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
    most probable component d*. The gain of a component,
    :meth:`moments`, and the posterior weight means, :meth:`posterior_mean` and
    :meth:`weights_mean`, are formed on demand (each is P x m per component).
    """

    def __init__(self, means: Tensor, covs: Tensor, log_weights: Tensor, factor: Tensor,
                 sigma2: Tensor, obs: ObservationModel, y: Tensor):
        self.means, self.factor, self.obs, self.y = means, factor, obs, y
        self.batched = means.ndim == 3
        self.own_span = factor.ndim == 3
        if self.own_span and not self.batched:
            raise ValueError("a factor per mixture (n, P, r) needs a batch of mixtures")
        sigma2 = torch.as_tensor(sigma2, dtype=means.dtype, device=means.device)
        self.sigma2 = sigma2
        s2 = sigma2.reshape(-1, 1, 1, 1) if self.own_span else sigma2      # broadcasts (n, C, ., .)
        hu = obs.project_factor(factor)                                      # ([n], m, r)
        hu_c = hu[:, None] if self.own_span else hu                          # ([n, 1], m, r)
        c_hut = covs @ hu_c.transpose(-1, -2)                                # (*b, C, r, m)
        self.chol = innovation_cholesky(hu_c, c_hut, s2, obs)                # (*b, C, m, m)
        self.prior_obs = obs.project_mean(means)                             # (*b, C, m)
        prior = Conditioned(None, self.chol, self.prior_obs)
        self.mahalanobis2 = mahalanobis2(prior, y[:, None, :])               # (n, C)
        self.log_marginal = log_marginal(prior, y[:, None, :], self.mahalanobis2)
        self.probs = torch.softmax(self.log_marginal + log_weights, -1)
        self.component = self.probs.argmax(-1)
        # Sigma H^T = U (C - sigma2 I) (H U)^T + sigma2 H^T
        self.inner = c_hut - s2 * hu_c.transpose(-1, -2)                     # (*b, C, r, m)
        self.ht = obs.transpose_dense()                                      # (P, m)

    def _index(self, component: int, rows: Tensor):
        return (rows, component) if self.batched else component

    def moments(self, component: int, rows: Tensor | None = None) -> Conditioned:
        """Sigma H^T, chol(H Sigma H^T + Sigma_y*) and H mu of one component (of the mixtures
        of ``rows`` when batched)."""
        i = self._index(component, rows)
        if self.own_span:
            cross = self.factor[rows] @ self.inner[i] + \
                self.sigma2[rows, None, None] * self.ht
        else:
            cross = self.factor @ self.inner[i] + self.sigma2 * self.ht
        return Conditioned(cross, self.chol[i], self.prior_obs[i])

    def posterior_mean(self, component: int, rows: Tensor) -> Tensor:
        """mu_new of eq. (7) of ``component`` for the observations ``rows``: (len(rows), P)."""
        i = self._index(component, rows)
        return posterior_mean(self.means[i], self.moments(component, rows), self.y[rows])

    def weights_mean(self) -> Tensor:
        """Posterior weight mean (n, P) of every observation on its component d*."""
        out = self.means.new_empty(self.y.shape[0], self.means.shape[-1])
        for c in torch.unique(self.component).tolist():
            rows = (self.component == c).nonzero()[:, 0]
            out[rows] = self.posterior_mean(c, rows)
        return out
