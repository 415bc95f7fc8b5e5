"""Static per-demonstration context (e.g. an object's measured planar pose) modelled jointly with
the basis weights.

A context group is a named vector of fixed size per demonstration, e.g. ``{"object": 3}`` for
(x [m], y [m], yaw [rad]) or ``{"objects": 12}`` for four such poses. The model appends the
context, standardised over the training demos (zero mean, unit standard deviation per value), to
every weight vector: w_ext = [w (P,), (c - offset) / scale (c,)]. Conditioning on an observed
context is then an observation y = H w_ext + eps like any other, with H selecting the context
entries and eps ~ N(0, context_noise / scale^2), the per-group measurement variance given in raw
units^2 (a motion-capture noise).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping

import torch
from torch import Tensor

from .conditioning import cholesky
from .em import GMM, EMSettings

DEFAULT_CONTEXT_NOISE = 1e-6   # raw units^2: 1 mm for a position in metres


def _finite_positive(raw) -> bool:
    try:
        value = float(raw)
    except (TypeError, ValueError):
        return False
    return not isinstance(raw, bool) and math.isfinite(value) and value > 0


class ContextSpec:
    """Ordered context groups ``{name: size}`` and their measurement noise.

    ``noise`` maps a group to one variance for all its values or to a sequence of ``size``
    variances (raw units^2, e.g. ``[1e-6, 1e-6, 7.6e-5]`` for 1 mm in x, y and 0.5 deg in yaw);
    groups not named get :data:`DEFAULT_CONTEXT_NOISE`.
    """

    def __init__(self, groups: Mapping[str, int], noise: Mapping | None = None):
        if not isinstance(groups, Mapping) or not groups:
            raise ValueError(f"context must be a non-empty mapping {{group: size}}, got "
                             f"{groups!r}")
        if noise is not None and not isinstance(noise, Mapping):
            raise ValueError(f"context_noise must be a mapping {{group: variance}}, got {noise!r}")
        self.sizes: dict[str, int] = {}
        for name, size in groups.items():
            if not isinstance(name, str) or isinstance(size, bool) or not isinstance(size, int) \
                    or size < 1:
                raise ValueError(f"context entry {name!r}: {size!r} must be a positive int size")
            self.sizes[name] = size
        noise = dict(noise or {})
        unknown = sorted(set(noise) - set(self.sizes))
        if unknown:
            raise ValueError(f"context_noise names unknown context group(s) {unknown}; the "
                             f"context has {list(self.sizes)}")
        self.noise: dict[str, list[float]] = {}
        for name, size in self.sizes.items():
            raw = noise.get(name, DEFAULT_CONTEXT_NOISE)
            values = list(raw) if isinstance(raw, (list, tuple)) else [raw] * size
            if len(values) != size or not all(_finite_positive(v) for v in values):
                raise ValueError(f"context_noise for group {name!r} must be a finite number > 0 "
                                 f"or {size} of them, got {raw!r}")
            self.noise[name] = [float(v) for v in values]
        self.slices: dict[str, slice] = {}
        start = 0
        for name, size in self.sizes.items():
            self.slices[name] = slice(start, start + size)
            start += size
        self.size = start

    def __repr__(self) -> str:
        return f"ContextSpec({self.sizes}, noise={self.noise})"

    def config(self) -> tuple[dict, dict]:
        """(groups, noise) as plain values, for a model's ``config()``."""
        return dict(self.sizes), {k: list(v) for k, v in self.noise.items()}

    def noise_vector(self, device=None, dtype=torch.float64) -> Tensor:
        """Raw-unit measurement variance of every context value (c,)."""
        return torch.tensor([v for name in self.sizes for v in self.noise[name]], device=device,
                            dtype=dtype)

    def indices(self, group: str) -> list[int]:
        if group not in self.slices:
            raise ValueError(f"unknown context group {group!r}; the model's context has "
                             f"{list(self.sizes)}")
        s = self.slices[group]
        return list(range(s.start, s.stop))

    # ------------------------------------------------------------------ validation
    def stack(self, context, n: int, *, device=None, dtype=torch.float64) -> Tensor:
        """The context of n demonstrations as one (n, c) tensor in group order.

        ``context``: a mapping {group: (n, size)} naming every group, or an (n, c) tensor/array.
        """
        if context is None:
            raise ValueError(f"this model has context {self.sizes}: pass the demos' context= "
                             f"(a mapping {{group: (N, size)}} or an (N, {self.size}) tensor), "
                             f"to fit, responsibilities and (arm_frame='object') preprocess")
        if isinstance(context, Mapping):
            unknown = sorted(set(context) - set(self.sizes))
            if unknown:
                raise ValueError(f"unknown context group(s) {unknown}; the model's context has "
                                 f"{list(self.sizes)}")
            missing = [g for g in self.sizes if g not in context]
            if missing:
                raise ValueError(f"context group(s) {missing} missing; the model's context has "
                                 f"{list(self.sizes)}")
            parts = [self._values(context[g], g, (n, self.sizes[g]), device, dtype)
                     for g in self.sizes]
            return torch.cat(parts, -1)
        return self._values(context, "context", (n, self.size), device, dtype)

    @staticmethod
    def _values(value, what: str, shape: tuple, device, dtype) -> Tensor:
        if isinstance(value, (str, bytes)) or isinstance(value, Mapping):
            raise ValueError(f"{what} must be an array of shape {shape}, got {type(value).__name__}")
        try:
            v = torch.as_tensor(value)
        except (TypeError, ValueError, RuntimeError) as e:
            raise ValueError(f"{what} must be an array of shape {shape}: {e}") from None
        if v.is_complex() or v.dtype == torch.bool:
            raise ValueError(f"{what} has dtype {v.dtype}; context values must be real numbers")
        if tuple(v.shape) != tuple(shape):
            raise ValueError(f"{what} has shape {tuple(v.shape)}; expected {shape}")
        if v.is_floating_point():
            v = v.to(device=device, dtype=dtype)
        else:
            v = v.to(device=device, dtype=dtype)
        if not bool(torch.isfinite(v).all()):
            raise ValueError(f"{what} holds NaN or inf")
        return v

    def observed(self, context, *, device=None, dtype=torch.float64
                 ) -> list[tuple[str, list[int], Tensor]]:
        """Observed context groups for conditioning: [(group, indices, values (*b, size))].

        ``context``: a mapping {group: (size,) or (B, size)} naming any subset of the groups, or
        a (c,) / (B, c) tensor of all of them.
        """
        if not isinstance(context, Mapping):
            try:
                v = torch.as_tensor(context)
            except (TypeError, ValueError, RuntimeError) as e:
                raise ValueError(f"context must be a mapping {{group: values}} or a tensor of "
                                 f"{self.size} values: {e}") from None
            if v.ndim not in (1, 2) or v.shape[-1] != self.size:
                raise ValueError(f"context has shape {tuple(v.shape)}; expected ({self.size},) or "
                                 f"(B, {self.size}) in group order {list(self.sizes)}")
            context = {g: v[..., s] for g, s in self.slices.items()}
        out = []
        for group, value in context.items():
            idx = self.indices(group)   # raises on an unknown group
            size = len(idx)
            if isinstance(value, (str, bytes, Mapping)):
                raise ValueError(f"context {group!r} must be an array of shape ({size},) or "
                                 f"(B, {size})")
            v = torch.as_tensor(value)
            if v.is_complex() or v.dtype == torch.bool:
                raise ValueError(f"context {group!r} has dtype {v.dtype}; context values must "
                                 f"be real numbers")
            if v.ndim not in (1, 2) or v.shape[-1] != size:
                raise ValueError(f"context {group!r} has shape {tuple(v.shape)}; expected "
                                 f"({size},) or (B, {size})")
            v = v.to(device=device, dtype=dtype)
            if not bool(torch.isfinite(v).all()):
                raise ValueError(f"context {group!r} holds NaN or inf")
            out.append((group, idx, v))
        return out


def standardiser(context: Tensor, eps: float = 1e-12) -> tuple[Tensor, Tensor]:
    """Offset and scale (c,) standardising training context (N, c): the mean and the
    (population) standard deviation; a value constant over the demos gets scale 1."""
    offset = context.mean(0)
    std = context.std(0, correction=0) if context.shape[0] > 1 else torch.zeros_like(offset)
    scale = torch.where(std > eps * (1 + offset.abs()), std, torch.ones_like(std))
    return offset, scale


# ---------------------------------------------------------------------- shared marginals
def tie_marginal(means: Tensor, covs: Tensor, lin: Tensor, target_mean: Tensor,
                 target_cov: Tensor) -> tuple[Tensor, Tensor]:
    """Gaussians N(m_d, C_d) (means (..., r), covs (..., r, r)) moved so that the marginal of
    the linear map x = L z (``lin`` (q, r)) is N(``target_mean`` (q,), ``target_cov`` (q, q))
    in every one of them, while the conditional of z given L z stays as it was:

        G = C L^T (L C L^T)^-1,   m' = m + G (m* - L m),   C' = C + G (S* - L C L^T) G^T.

    For L selecting some coordinates this is the joint of a linear-Gaussian expert p(rest | x)
    (the regression of the rest on x, unchanged) with the shared input density N(m*, S*). A
    projection: applied twice it changes nothing. Cholesky solves, no inverse."""
    lc = lin @ covs                                                     # (..., q, r)
    lcl = lc @ lin.T                                                    # (..., q, q)
    chol = cholesky(0.5 * (lcl + lcl.transpose(-1, -2)), "marginal covariance L C L^T")
    gain_t = torch.cholesky_solve(lc, chol)                             # G^T (..., q, r)
    shift = target_mean - means @ lin.T                                 # (..., q)
    new_means = means + (shift[..., None, :] @ gain_t)[..., 0, :]
    new_covs = covs + gain_t.transpose(-1, -2) @ (target_cov - lcl) @ gain_t
    return new_means, 0.5 * (new_covs + new_covs.transpose(-1, -2))


@dataclass(frozen=True)
class SharedMarginalEM(EMSettings):
    """EM settings whose M-step (eq. 9) is followed by :func:`tie_marginal`: every component
    keeps its own conditional of the weights given x = L z, and x has one marginal
    N(``target_mean``, ``target_cov``) for all components (fixed: that of the demos). The EM is
    then that of a mixture of linear-Gaussian experts with a shared input density: the
    responsibilities are those of p(z | L z, d) p(d), since p(L z) is common to all d."""

    lin: Tensor | None = field(default=None, compare=False)
    target_mean: Tensor | None = field(default=None, compare=False)
    target_cov: Tensor | None = field(default=None, compare=False)

    def m_step(self, nk: Tensor, sz: Tensor, szz: Tensor, n: Tensor,
               symmetric: bool = True) -> GMM:
        gmm = super().m_step(nk, sz, szz, n, symmetric=symmetric)
        return self.tie(gmm)

    def tie(self, gmm: GMM) -> GMM:
        means, covs = tie_marginal(gmm.means, gmm.covs, self.lin, self.target_mean,
                                   self.target_cov)
        return GMM(gmm.log_weights, means, covs, gmm.log_likelihood, gmm.history, gmm.n_iter)
