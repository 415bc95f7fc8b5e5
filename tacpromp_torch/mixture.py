"""A mixture of Tactile ProMPs over joint tactile / hand / arm trajectories (sections II-C, II-D).

Data flow: demos (N, T_i, D) -> resample to phase -> sign-consistent quaternions -> min-max
scaled tactile (eq. 13) -> basis weights (eq. 2) -> Gaussian mixture in weight space by EM
(eqs. 8-9) -> condition on desired observations with per-group noise (eqs. 6-7) on the most
probable component (eq. 10) -> posterior over trajectories in raw units.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from functools import partial
from typing import Mapping, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from . import conditioning as cond
from .basis import fit_weights, gaussian_basis, phase, resample, trajectories_from_weights
from .em import COV_MODELS, GMM, EMSettings, EMState
from .layout import ChannelLayout
from .orientation import make_sign_consistent, normalize
from .posterior import TrajectoryPosterior
from .scaling import fit_minmax

_FITTED = ("offset", "scale", "quat_ref", "mean", "factor", "core", "sigma2", "log_weights",
           "prior_var")
INITS = ("both", "weights")


class ExtrapolationWarning(UserWarning):
    """A conditioning target lies far outside the training data (see ``condition``)."""

HALF = (torch.float16, torch.bfloat16)


def _is_int(value) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _is_real(value) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and \
        not isinstance(value, (bool, np.bool_)) and math.isfinite(value)


def refuse_half(dtype: torch.dtype, what: str) -> None:
    """Half precision (float16, bfloat16) is refused: the Cholesky factorisations and the
    least-squares basis fit need float32 or float64 (float16 has 3 significant digits)."""
    if dtype in HALF:
        raise ValueError(f"{what} are {dtype}: half precision is not supported (the Cholesky "
                         f"factorisations need float32 or float64); convert with .float() or "
                         f".double()")


def as_demo_list(demos, num_channels: int) -> list[Tensor]:
    """Validate demonstrations: an (N, T, D) tensor/array or a list of (T_i, D) ones."""
    if isinstance(demos, Tensor) or hasattr(demos, "__array__"):
        demos = torch.as_tensor(demos)
        if demos.ndim == 2:
            raise ValueError(f"got one array of shape {tuple(demos.shape)}: pass demonstrations "
                             f"as (N, T, {num_channels}) or a list of (T_i, {num_channels})")
        if demos.ndim != 3:
            raise ValueError(f"demonstrations must be (N, T, {num_channels}), got shape "
                             f"{tuple(demos.shape)}")
        if demos.shape[0] == 0:
            raise ValueError("no demonstrations given")
        refuse_half(demos.dtype, "the demonstrations")
        if demos.is_floating_point() and demos.shape[2] == num_channels and \
                demos.shape[1] >= 2 and bool(torch.isfinite(demos).all()):
            return list(demos)        # one check for the whole batch
        demos = list(demos)
    elif isinstance(demos, (list, tuple)):
        demos = [torch.as_tensor(d) for d in demos]
    else:
        raise TypeError(f"demonstrations must be a tensor or a list of tensors, got "
                        f"{type(demos).__name__}")
    if not demos:
        raise ValueError("no demonstrations given")
    out = []
    for i, d in enumerate(demos):
        refuse_half(d.dtype, f"demo {i}")
        if d.is_complex() or d.dtype == torch.bool:
            raise ValueError(f"demo {i} has dtype {d.dtype}; demonstrations must be real numbers")
        if not d.is_floating_point():
            d = d.to(torch.float64)
        if d.ndim != 2 or d.shape[1] != num_channels:
            raise ValueError(f"demo {i} has shape {tuple(d.shape)}; the layout has "
                             f"{num_channels} channels, so each demo must be (T, {num_channels})")
        if d.shape[0] < 2:
            raise ValueError(f"demo {i} has {d.shape[0]} step(s); at least 2 are needed")
        if not bool(torch.isfinite(d).all()):
            bad = (~torch.isfinite(d)).nonzero()[0].tolist()
            raise ValueError(f"demo {i} holds NaN or inf (first at step {bad[0]}, channel "
                             f"{bad[1]})")
        out.append(d)
    return out


def weight_span(centred: Tensor, max_rank: int | None = None) -> tuple[Tensor, Tensor]:
    """Orthonormal basis U (P, r) of the row span of centred weights (N, P), and the variance per
    dimension of what a rank limit discards (0 when r is the full rank).

    With ``max_rank`` below the rank only the leading directions are kept, as in probabilistic
    PCA; the discarded variance is spread over the other P - r directions.
    """
    n, p = centred.shape
    if max_rank is not None and 2 * (max_rank + 16) < min(n, p):
        # many demos: a randomised SVD of the leading directions (seeded: deterministic), the
        # discarded variance from the Frobenius norm, never a full SVD of (N, P)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(0)
            _, s, v = torch.svd_lowrank(centred, q=max_rank + 16, niter=4)
        s, vh = s[:max_rank], v[:, :max_rank].T
        r = rank = int((s > s.max() * 1e-12).sum())
        s, vh = s[:r], vh[:r]
        extra = ((centred ** 2).sum() - (s ** 2).sum()).clamp_min(0) / (n * max(p - r, 1))
        return vh.T.contiguous(), extra
    _, s, vh = torch.linalg.svd(centred, full_matrices=False)
    tol = s.max().clamp_min(1e-300) * max(centred.shape) * torch.finfo(centred.dtype).eps
    rank = int((s > tol).sum())
    r = rank if max_rank is None else min(rank, max_rank)
    extra = (s[r:rank] ** 2).sum() / (n * max(p - r, 1))
    if r == 0:  # every demo identical: keep one direction so shapes stay valid
        u = torch.zeros(p, 1, dtype=centred.dtype, device=centred.device)
        u[0, 0] = 1.0
        return u, extra
    return vh[:r].T.contiguous(), extra


@dataclass
class WeightSpan:
    """Weights in the coordinates of their span: w = mu0 + U z (+ what a rank limit drops)."""

    mu0: Tensor      # (P,)
    factor: Tensor   # U (P, r)
    z: Tensor        # (N, r)
    sigma2: Tensor   # () variance of every direction outside the span
    const: float     # what the directions outside the span add to the mean log-likelihood


@dataclass
class FitData:
    """The demonstrations of a fit, prepared once (:meth:`TacProMPMixture.prepare_fit`)."""

    raw: Tensor                 # (N, T, D) resampled, sign-consistent, raw units
    span: WeightSpan            # their weights in span coordinates
    features: Tensor | None     # (N, f) what seeds half the EM restarts
    device: torch.device        # of the demonstrations: the fitted model's device and dtype
    dtype: torch.dtype


class TacProMPMixture(nn.Module):
    """Gaussian mixture of Tactile ProMPs, fit by EM on unlabelled demonstrations.

    Args:
        n_components: number of mixture components D (section II-D).
        layout: ordered channel groups, default ``{"tactile": 15, "hand": 5, "arm": 7}``.
        noise: measurement noise variance per group (Sigma_y*, Table III), normalised units.
        num_basis: K Gaussian basis functions per channel. num_steps: T phase steps.
        basis_width: basis standard deviation in phase units (default: the centre spacing).
        ridge: lambda of the regularised least-squares weights (section II-B).
        reg: diagonal loading of every weight covariance (also the variance of weight directions
            no demonstration visits).
        covariance: ``"shrunk"`` (default): each component's covariance shrunk linearly towards
            the pooled within-component covariance, (n_d S_d + kappa S_pool) / (n_d + kappa)
            (regularised discriminant analysis; not a MAP estimate: see ``em.py``); ``"full"``:
            maximum likelihood plus ``reg``; ``"tied"``: one pooled covariance.
        shrinkage: kappa, the weight (in demos) of the pooled covariance in ``"shrunk"``.
        orientation: group whose last four channels are a unit quaternion (w, x, y, z);
            ``"auto"`` = ``"arm"`` if the layout has a 7-channel arm group; ``None`` for joints.
        scale_groups: groups min-max scaled by eq. (13) (default the tactile group).
        scale_range: (a, b), the interval eq. (13) maps those groups to over the training demos:
            (0, 1) as the paper's formula (default), (-1, 1) as its text. The noise of those
            groups (``noise``) is in these normalised units.
        n_init, max_iter, tol: EM restarts (k-means++), iterations, relative tolerance.
        seed: an int in 0 .. 2**63 - 1 seeding the k-means++ restarts; the same seed gives the
            same fit, on any device and inside any batch (restart j of every fit draws the same
            uniforms, see ``em.restart_uniforms``).
        max_rank: at most this many directions of the weights' span are modelled (exact when the
            demos span fewer, e.g. any set of <= 257 demos); beyond it the leading directions are
            kept and the rest becomes isotropic variance, as in probabilistic PCA. None: no limit.
        init: EM starting points: ``"both"`` (default) runs ``n_init`` k-means++ starts on the
            weights and ``n_init`` on the demos' final states, and keeps the most likely fit;
            ``"weights"`` only the former (see ``em.restarts``).

    Every hyper-parameter is checked at construction (a ValueError naming it). Demonstrations
    may be float32 or float64 (the fit is computed in float64 and stored in the demos' dtype);
    half precision (float16, bfloat16) is refused, for demos and for ``.half()`` /
    ``.to(torch.float16)`` of a model, since the Cholesky factorisations need at least float32.

    Example::

        layout = {"tactile": 15, "hand": 5, "arm": 7}          # channel order in the data
        noise = {"tactile": 1e-2, "hand": 1e-3, "arm": 1e-4}   # Sigma_y* per group (Table III)
        model = TacProMPMixture(n_components=3, layout=layout, noise=noise, seed=0)
        model.fit(demos)                        # (N, T, 27) raw units: mN, rad, m + wxyz
        post = model.condition({"tactile": s_star}, at=-1)     # s_star (15,) mN
        post.mean, post.variance, post.component                # (T, 27), (T, 27), ()
    """

    def __init__(self, n_components: int = 14, layout: Mapping[str, int] | None = None,
                 noise: Mapping[str, float] | None = None, *, num_basis: int = 50,
                 num_steps: int = 200, basis_width: float | None = None, ridge: float = 1e-6,
                 reg: float = 1e-6, covariance: str = "shrunk", shrinkage: float = 4.0,
                 orientation: str | None = "auto", scale_groups: Sequence[str] = ("tactile",),
                 n_init: int = 5, max_iter: int = 200, tol: float = 1e-7, seed: int = 0,
                 max_rank: int | None = 256, init: str = "both",
                 scale_range: Sequence[float] = (0.0, 1.0)):
        super().__init__()
        for name, value, low in (("n_components", n_components, 1), ("num_basis", num_basis, 1),
                                 ("num_steps", num_steps, 2), ("n_init", n_init, 1),
                                 ("max_iter", max_iter, 1)):
            if not _is_int(value) or value < low:
                raise ValueError(f"{name} must be an int >= {low}, got {value!r}")
        if not _is_int(seed) or not 0 <= seed < 2 ** 63:
            raise ValueError(f"seed must be an int in 0 .. 2**63 - 1, got {seed!r}")
        if covariance not in COV_MODELS:
            raise ValueError(f"covariance must be one of {COV_MODELS}, got {covariance!r}")
        for name, value in (("ridge", ridge), ("reg", reg), ("shrinkage", shrinkage),
                            ("tol", tol)):
            if not (_is_real(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if reg <= 0:
            raise ValueError("reg must be > 0: it keeps the weight covariances well-posed")
        if basis_width is not None and not (_is_real(basis_width) and basis_width > 0):
            raise ValueError(f"basis_width must be None or a finite number > 0, got "
                             f"{basis_width!r}")
        if isinstance(scale_groups, str) or not isinstance(scale_groups, (list, tuple)):
            raise ValueError(f"scale_groups must be a list of group names, got {scale_groups!r}")
        self.layout = ChannelLayout(layout, noise)
        self.n_components = n_components
        self.num_basis, self.num_steps, self.basis_width = num_basis, num_steps, basis_width
        self.ridge, self.reg, self.covariance, self.shrinkage = ridge, reg, covariance, shrinkage
        self.n_init, self.max_iter, self.tol, self.seed = n_init, max_iter, tol, seed
        if max_rank is not None and (not isinstance(max_rank, int) or max_rank < 1):
            raise ValueError(f"max_rank must be None or an int >= 1, got {max_rank!r}")
        self.max_rank = max_rank
        if init not in INITS:
            raise ValueError(f"init must be one of {INITS}, got {init!r}")
        self.init = init
        for g in scale_groups:
            self.layout.channels(g)  # raises on an unknown group
        self.scale_groups = tuple(scale_groups)
        if isinstance(scale_range, str) or not isinstance(scale_range, (list, tuple)) or \
                len(scale_range) != 2 or not all(_is_real(v) for v in scale_range) or \
                not scale_range[0] < scale_range[1]:
            raise ValueError(f"scale_range must be two finite numbers (a, b) with a < b, got "
                             f"{scale_range!r}")
        self.scale_range = (float(scale_range[0]), float(scale_range[1]))
        if orientation is not None and not isinstance(orientation, str):
            raise ValueError(f"orientation must be 'auto', None or a group name, got "
                             f"{orientation!r}")
        if orientation == "auto":
            orientation = "arm" if self.layout.sizes.get("arm") == 7 else None
        if orientation is not None:
            chans = self.layout.channels(orientation)
            if len(chans) < 4:
                raise ValueError(f"orientation group {orientation!r} has {len(chans)} channels; "
                                 f"its last four must be a quaternion (w, x, y, z)")
        self.orientation = orientation
        self._quat = self.layout.channels(orientation)[-4:] if orientation else []
        self.register_buffer("basis", gaussian_basis(phase(num_steps), num_basis, basis_width),
                             persistent=False)
        self.register_buffer("noise_var", self.layout.noise_vector(), persistent=False)
        for name in _FITTED:
            self.register_buffer(name, torch.empty(0, dtype=torch.float64))
        self.history_: list[float] = []      # mean log-likelihood per EM iteration
        self.n_iter_ = 0
        self.log_likelihood_: float | None = None

    # ------------------------------------------------------------------ bookkeeping
    @property
    def num_channels(self) -> int:
        return self.layout.num_channels

    @property
    def fitted(self) -> bool:
        return self.mean.numel() > 0

    def config(self) -> dict:
        """Constructor arguments: ``type(model)(**model.config())`` rebuilds an unfitted twin."""
        cfg = dict(layout=dict(self.layout.sizes), noise=dict(self.layout.noise),
                   num_basis=self.num_basis, num_steps=self.num_steps,
                   basis_width=self.basis_width, ridge=self.ridge, reg=self.reg,
                   covariance=self.covariance, shrinkage=self.shrinkage,
                   orientation=self.orientation, scale_groups=list(self.scale_groups),
                   n_init=self.n_init, max_iter=self.max_iter, tol=self.tol, seed=self.seed,
                   max_rank=self.max_rank, init=self.init, scale_range=list(self.scale_range))
        if type(self) is TacProMPMixture:
            cfg["n_components"] = self.n_components
        return cfg

    def _require_fitted(self):
        if not self.fitted:
            raise RuntimeError(f"{type(self).__name__} is not fitted: call .fit(demos) first")

    def _apply(self, fn, *args, **kwargs):
        # .half(), .bfloat16(), .to(torch.float16): refused before anything is converted
        probe = fn(torch.zeros((), dtype=torch.float64))
        refuse_half(probe.dtype, f"{type(self).__name__} parameters")
        return super()._apply(fn, *args, **kwargs)

    def validate_state_dict(self, state: Mapping[str, Tensor], where: str = "state dict") -> None:
        """Check a fitted state (``state_dict()`` of a fitted model of this configuration)
        before it is loaded: every buffer present, none extra, finite floating tensors of
        mutually consistent shapes, positive-definite component covariances. Raises a
        ValueError naming the problem."""
        if not isinstance(state, Mapping):
            raise ValueError(f"{where}: expected a mapping of tensors, got {type(state).__name__}")
        missing = [k for k in _FITTED if k not in state]
        extra = sorted(set(state) - set(_FITTED))
        if missing or extra:
            raise ValueError(f"{where}: " + "; ".join(
                ([f"missing keys {missing}"] if missing else []) +
                ([f"unexpected keys {extra}"] if extra else [])))
        for k in _FITTED:
            v = state[k]
            if not isinstance(v, Tensor) or not v.is_floating_point():
                raise ValueError(f"{where}: {k!r} must be a floating-point tensor, got "
                                 f"{getattr(v, 'dtype', type(v).__name__)}")
            if not bool(torch.isfinite(v).all()):
                raise ValueError(f"{where}: {k!r} holds NaN or inf")
        d, k_basis, t = self.num_channels, self.num_basis, self.num_steps
        p = d * k_basis
        c = state["log_weights"].shape[0] if state["log_weights"].ndim == 1 else -1
        r = state["factor"].shape[-1] if state["factor"].ndim == 2 else -1
        want = {"offset": (d,), "scale": (d,), "mean": (c, p), "factor": (p, r),
                "core": (c, r, r), "sigma2": (), "log_weights": (c,), "prior_var": (c, t, d)}
        for k, shape in want.items():
            if tuple(state[k].shape) != shape or c < 1 or r < 1:
                raise ValueError(f"{where}: {k!r} has shape {tuple(state[k].shape)}, expected "
                                 f"{shape} for {d} channels, {k_basis} basis functions, "
                                 f"{t} steps, {c} components and a span of rank {r}")
        q = state["quat_ref"]
        if (self._quat and (q.ndim != 2 or q.shape[1] != 4 or q.shape[0] < 1)) or \
                (not self._quat and q.numel() != 0):
            raise ValueError(f"{where}: 'quat_ref' has shape {tuple(q.shape)}, expected "
                             f"{'(M, 4)' if self._quat else '(0,)'}")
        if type(self) is TacProMPMixture and c != self.n_components:
            raise ValueError(f"{where}: {c} components in the state, {self.n_components} in the "
                             f"configuration")
        if not bool((state["scale"] > 0).all()) or float(state["sigma2"]) <= 0:
            raise ValueError(f"{where}: 'scale' and 'sigma2' must be positive")
        _, info = torch.linalg.cholesky_ex(state["core"].to(torch.float64))
        if bool((info != 0).any()):
            raise ValueError(f"{where}: 'core' (the component covariances) is not positive "
                             f"definite")

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # Fitted buffers have data-dependent shapes: take them from the checkpoint.
        for name in _FITTED:
            key = prefix + name
            if key in state_dict:
                ref = getattr(self, name)
                setattr(self, name, torch.empty_like(state_dict[key], device=ref.device))
        weights = state_dict.get(prefix + "log_weights")
        if weights is not None and weights.numel() > 0:   # an unfitted state keeps its config
            self.n_components = weights.shape[0]
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    # ------------------------------------------------------------------ preprocessing
    def preprocess(self, demos, fit: bool = False) -> tuple[Tensor, Tensor]:
        """Demos -> (raw, normalised) trajectories (N, T, D) in float64.

        ``raw`` is resampled to T phase steps with sign-consistent quaternions (the ground truth
        that predictions are scored against); ``normalised`` has eq. (13) applied. With
        ``fit=True`` the quaternion reference and the min-max scaler are fit on these demos.
        """
        demos = as_demo_list(demos, self.num_channels)
        traj = resample([d.to(torch.float64) for d in demos], self.num_steps)
        if self._quat:
            q = traj[..., self._quat]
            err = (q.norm(dim=-1) - 1).abs().mean()
            if float(err) > 0.05:
                raise ValueError(f"channels {self._quat} of group {self.orientation!r} are not "
                                 f"unit quaternions (mean | |q| - 1 | = {float(err):.3f}); if "
                                 f"that group holds joint angles, pass orientation=None "
                                 f"(train.py: data.arm=joints)")
            ref = None if fit or self.quat_ref.numel() == 0 else self.quat_ref.to(q)
            q, finals = make_sign_consistent(q, ref)
            traj = traj.clone()
            traj[..., self._quat] = q
            if fit:
                self.quat_ref = finals.clone()
        if fit:
            chans = [c for g in self.scale_groups for c in self.layout.channels(g)]
            self.offset, self.scale = fit_minmax(traj, chans, value_range=self.scale_range)
        offset, scale = self.offset.to(traj), self.scale.to(traj)
        return traj, (traj - offset) / scale

    def weights(self, normalised: Tensor) -> Tensor:
        """Stacked weight vectors (N, D*K) of normalised trajectories (N, T, D), eq. (4)."""
        w = fit_weights(normalised, self.basis.to(normalised), self.ridge)
        return w.reshape(w.shape[0], -1)

    # ------------------------------------------------------------------ fitting
    def fit(self, demos, callback=None) -> "TacProMPMixture":
        """Fit on demonstrations: (N, T, D) or a list of (T_i, D) tensors, raw units.

        ``callback(iteration, log_likelihood)`` is called after every EM iteration with the
        highest mean per-demo log-likelihood over the restarts. The model's device and dtype
        become those of the demonstrations.

        Example::

            from tacpromp_torch.synthetic import multimodal_demos
            demos, labels, _ = multimodal_demos(n_per_mode=10, n_modes=3)
            model = TacProMPMixture(3, seed=0).fit(demos)
            model.n_iter_, model.log_likelihood_, model.history_   # EM iterations, per-demo ll
        """
        data = self.prepare_fit(demos)
        const = data.span.const
        report = None if callback is None else \
            (lambda it, ll: callback(it, float(ll.max()) + const))
        return self.store_fit(data, self.start_em(data).run(report).result())

    def prepare_fit(self, demos) -> FitData:
        """Everything a fit needs before EM: the quaternion reference and the min-max scaling fit
        on ``demos`` (``preprocess(fit=True)``), the demos' weight span and the features that seed
        half the restarts. The model is float64 until :meth:`store_fit`."""
        demos = as_demo_list(demos, self.num_channels)
        need = max(2, self.n_components)
        if len(demos) < need:
            raise ValueError(f"{len(demos)} demonstrations for {self.n_components} components: "
                             f"need at least {need}")
        device, dtype = demos[0].device, demos[0].dtype
        self.to(device=device, dtype=torch.float64)
        raw, normalised = self.preprocess(demos, fit=True)
        span = self.span(self.weights(normalised))
        return FitData(raw, span, self.init_features(normalised), device, dtype)

    def em_settings(self, n_components: int | None = None) -> EMSettings:
        """This model's EM settings, for ``n_components`` (default: the model's)."""
        k = self.n_components if n_components is None else n_components
        return EMSettings(k, self.covariance, self.reg, self.shrinkage, self.tol, self.max_iter)

    def start_em(self, data: FitData, n_components: int | None = None,
                 mask: Tensor | None = None, init_resp: Tensor | None = None) -> EMState:
        """The EM of ``data`` at its starting points (see :meth:`EMState.start`): one fit on all
        demos, or with ``mask`` (B, N) one fit per row on the demos it marks True."""
        z, feats = data.span.z[None], data.features
        feats = None if feats is None else feats[None]
        if mask is not None:
            z = z.expand(mask.shape[0], -1, -1)
            feats = None if feats is None else feats.expand(mask.shape[0], -1, -1)
        return EMState(self.em_settings(n_components)).start(
            z, mask, n_init=self.n_init, seed=self.seed, features=feats, init_resp=init_resp)

    def store_fit(self, data: FitData, gmm: GMM) -> "TacProMPMixture":
        """Keep the fitted mixture ``gmm`` (batch 1, in the span coordinates of ``data``) in the
        model's buffers, with its EM history, in the device and dtype of the demonstrations."""
        span = data.span
        factor = span.factor
        self.factor = factor
        self.mean = span.mu0 + gmm.means[0] @ factor.T
        self.core = gmm.covs[0]
        self.log_weights = gmm.log_weights[0]
        self.sigma2 = span.sigma2
        self.prior_var = cond.trajectory_prior_variance(self.basis.to(factor), factor, self.core,
                                                        self.sigma2, self.num_channels)
        self.history_ = (gmm.history[:, 0] + span.const).tolist()
        self.n_iter_ = gmm.n_iter
        self.log_likelihood_ = float(gmm.log_likelihood[0]) + span.const
        return self.to(device=data.device, dtype=data.dtype)

    def span(self, w: Tensor) -> WeightSpan:
        """Coordinates of weights (N, P) in their span (exact up to ``max_rank``)."""
        mu0 = w.mean(0)
        centred = w - mu0
        factor, extra = weight_span(centred, self.max_rank)
        z = centred @ factor
        sigma2 = self.reg + float(extra)
        resid = float(((centred ** 2).sum(-1) - (z ** 2).sum(-1)).clamp_min(0).mean())
        p, r = factor.shape
        const = -0.5 * (p - r) * math.log(2 * math.pi * sigma2) - 0.5 * resid / sigma2
        return WeightSpan(mu0, factor, z, torch.tensor(sigma2, dtype=w.dtype, device=w.device),
                          const)

    def init_features(self, normalised: Tensor) -> Tensor | None:
        """Standardised final states (N, D) of normalised demos, seeding half the EM starts."""
        if self.init != "both":
            return None
        final = normalised[:, -1, :]
        return (final - final.mean(0)) / final.std(0).clamp_min(1e-9)

    # ------------------------------------------------------------------ the trajectory prior
    def to_raw(self, traj: Tensor, var: Tensor | None = None, *, offset: Tensor | None = None,
               scale: Tensor | None = None):
        """Normalised trajectories (..., T, D) (and per-step variances) in raw units: eq. (13)
        undone and the orientation normalised to a unit quaternion. ``offset`` and ``scale``
        (..., 1, D) replace the model's scaler (e.g. one per cross-validation fold)."""
        offset = self.offset if offset is None else offset
        scale = self.scale if scale is None else scale
        traj = traj * scale + offset
        if self._quat:
            quat = normalize(traj[..., self._quat])
            traj = torch.cat([traj[..., :self._quat[0]], quat, traj[..., self._quat[-1] + 1:]], -1)
        if var is None:
            return traj
        return traj, var * scale ** 2

    def mean_trajectory(self, w: Tensor) -> Tensor:
        """Psi w of eq. (3): normalised weight vectors (..., P) -> trajectories (..., T, D)."""
        w = w.reshape(*w.shape[:-1], self.num_channels, self.num_basis)
        return trajectories_from_weights(w, self.basis.to(w))

    def trajectory_distribution(self) -> tuple[Tensor, Tensor]:
        """Prior mean and per-step variance of every component, eq. (3): (n_components, T, D)."""
        self._require_fitted()
        return self.to_raw(self.mean_trajectory(self.mean), self.prior_var)

    @property
    def mixture_weights(self) -> Tensor:
        """alpha_d = p(d): (n_components,)."""
        return self.log_weights.exp()

    def _sample_weights(self, comp: Tensor, generator) -> Tensor:
        """w ~ N(mu_d, Sigma_d) for each entry of comp (n,): (n, P)."""
        n, r = comp.shape[0], self.factor.shape[1]
        p = self.factor.shape[0]
        opts = dict(device=self.mean.device, dtype=self.mean.dtype)
        chol = cond.cholesky(self.core, "component covariance")
        xi = torch.randn(n, r, 1, generator=generator, **opts)
        xo = torch.randn(n, p, generator=generator, **opts)
        inside = self.factor @ (chol[comp] @ xi)[..., 0].T                   # (P, n)
        outside = xo - (xo @ self.factor) @ self.factor.T
        return self.mean[comp] + inside.T + self.sigma2.sqrt() * outside

    def sample(self, n: int, generator: torch.Generator | None = None) -> Tensor:
        """Trajectories from the prior mixture: (n, T, D), raw units."""
        self._require_fitted()
        comp = torch.multinomial(self.mixture_weights, n, replacement=True, generator=generator)
        return self.to_raw(self.mean_trajectory(self._sample_weights(comp, generator)))

    def log_prob_weights(self, w: Tensor) -> Tensor:
        """log N(w | mu_d, Sigma_d) of normalised weight vectors w (N, P): (N, n_components)."""
        self._require_fitted()
        diff = w[:, None, :] - self.mean[None]                               # (N, C, P)
        a = diff @ self.factor                                               # (N, C, r)
        resid = (diff ** 2).sum(-1) - (a ** 2).sum(-1)
        chol = cond.cholesky(self.core, "component covariance")
        white = torch.linalg.solve_triangular(chol[None], a[..., None], upper=False)[..., 0]
        p, r = self.factor.shape
        logdet = 2 * chol.diagonal(dim1=-2, dim2=-1).log().sum(-1) + (p - r) * self.sigma2.log()
        maha = (white ** 2).sum(-1) + resid.clamp_min(0) / self.sigma2
        return -0.5 * (maha + logdet + p * math.log(2 * math.pi))

    def responsibilities(self, demos) -> Tensor:
        """p(d | whole demonstration) (N, n_components), eq. (8) for new demos."""
        _, normalised = self.preprocess(demos)
        w = self.weights(normalised.to(self.mean))
        return torch.softmax(self.log_prob_weights(w) + self.log_weights, -1)

    # ------------------------------------------------------------------ conditioning
    def observation(self, observations: Mapping, at: int | Sequence[int] = -1
                    ) -> tuple[cond.ObservationModel, Tensor, tuple]:
        """The observation model H of eq. (5) for ``observations`` {group: raw values} at steps
        ``at`` (see :meth:`condition` for the shapes), the normalised targets y (*b, m) and the
        batch shape *b."""
        scalar_at = isinstance(at, int) and not isinstance(at, bool)
        idx = self._steps([at] if scalar_at else list(at))
        channels, values, batch = [], [], None
        opts = dict(device=self.offset.device, dtype=self.offset.dtype)
        for group, value in observations.items():
            chans = self.layout.channels(group)  # raises on an unknown group
            v = torch.as_tensor(value).to(**opts)
            want = (len(chans),) if scalar_at else (len(idx), len(chans))
            if tuple(v.shape[-len(want):]) != want or v.ndim > len(want) + 1:
                raise ValueError(f"observation of {group!r} has shape {tuple(v.shape)}; expected "
                                 f"{want} or (B, {', '.join(map(str, want))})")
            if not bool(torch.isfinite(v).all()):
                raise ValueError(f"observation of {group!r} holds NaN or inf")
            if scalar_at:
                v = v.unsqueeze(-2)
            b = tuple(v.shape[:-2])
            if batch is not None and b != batch:
                raise ValueError(f"observations disagree in batch shape: {batch} and {b}")
            batch = b
            channels += chans
            values.append(v)
        y = torch.cat(values, -1) if len(values) > 1 else values[0]
        ch = torch.tensor(channels, device=opts["device"], dtype=torch.long)
        y = (y - self.offset[ch]) / self.scale[ch]
        obs = cond.ObservationModel(self.basis.to(**opts)[idx], ch,
                                    self.noise_var.to(**opts)[ch], self.num_channels)
        return obs, y.reshape(*batch, -1), batch

    def _steps(self, steps: list) -> list[int]:
        """Time steps (ints in -T .. T-1) as indices 0 .. T-1."""
        if not steps:
            raise ValueError("at must name at least one time step")
        t = self.num_steps
        for s in steps:
            if not isinstance(s, int) or isinstance(s, bool):
                raise TypeError(f"time steps must be ints, got {s!r}")
            if not -t <= s < t:
                raise ValueError(f"time step {s} is out of range for {t} steps "
                                 f"(valid: {-t} .. {t - 1})")
        return [s % t for s in steps]

    def _prior_posterior(self) -> TrajectoryPosterior:
        mean, var = self.trajectory_distribution()
        comp = self.log_weights.argmax()
        probs = self.mixture_weights
        return TrajectoryPosterior(mean[comp], var[comp], comp, probs, torch.zeros_like(probs),
                                   self.mean[comp])

    def condition(self, observations: Mapping[str, Tensor], at: int | Sequence[int] = -1,
                  mixture: bool = False, extrapolation_level: float = 1 - 1e-6
                  ) -> TrajectoryPosterior:
        """Condition on desired observations, e.g. ``{"tactile": s_star}`` at the last step.

        ``observations`` maps group names to raw-unit values of shape (c,) or (B, c) for an int
        ``at``, (len(at), c) or (B, len(at), c) for a list. Conditioning happens on the most
        probable component d* (eq. 10); with ``mixture=True`` every component is conditioned and
        the posterior mixture is returned moment-matched (mean and variance of the mixture).

        Extrapolation: an observation whose squared Mahalanobis distance under d*'s predictive
        exceeds the ``extrapolation_level`` quantile of the chi-square distribution with m (the
        number of observed values) degrees of freedom is flagged (``posterior.extrapolating``,
        ``posterior.mahalanobis``) and an :class:`ExtrapolationWarning` is issued: the
        posterior then extrapolates the linear-Gaussian model far beyond the demonstrations
        (e.g. arm poses far away) rather than inferring from them.

        Example::

            post = model.condition({"tactile": s_star}, at=-1)          # s_star (15,) or (B, 15)
            post = model.condition({"tactile": S, "hand": H}, at=[150, 199])  # S (2, 15), H (2, 5)
            post.mean[..., model.layout.slices["arm"]]     # the inferred arm trajectory (T, 7)
            post.component_probs, post.extrapolating       # p(d | y*) (eq. 10); far from the demos?
        """
        if not (isinstance(extrapolation_level, float) and 0 < extrapolation_level < 1):
            raise ValueError(f"extrapolation_level must be a float in (0, 1), got "
                             f"{extrapolation_level!r}")
        self._require_fitted()
        if not isinstance(observations, Mapping):
            raise TypeError("observations must be a mapping {group: values}")
        if not observations:
            return self._prior_posterior()
        obs, y, batch = self.observation(observations, at)
        cm = cond.MixtureConditioning(self.mean, self.core, self.log_weights, self.factor,
                                      self.sigma2, obs, y.reshape(-1, y.shape[-1]))
        if mixture:
            w, traj, var = self._moment_matched(cm)
        else:
            w = cm.weights_mean()
            traj = self.mean_trajectory(w)
            comps, which = torch.unique(cm.component, return_inverse=True)
            var = torch.stack([self._posterior_variance(cm, c) for c in comps.tolist()])[which]
        traj, var = self.to_raw(traj, var)
        shape = lambda x: x.reshape(*batch, *x.shape[1:])  # noqa: E731
        rows = torch.arange(cm.y.shape[0], device=cm.y.device)
        maha2 = cm.mahalanobis2[rows, cm.component]
        limit = cond.chi2_quantile(extrapolation_level, cm.y.shape[-1])
        extrapolating = maha2 > limit
        if bool(extrapolating.any()):
            worst = int(maha2.argmax())
            warnings.warn(
                f"{int(extrapolating.sum())} of {len(rows)} targets lie far outside the training "
                f"data: Mahalanobis distance {float(maha2[worst].sqrt()):.3g} under component "
                f"{int(cm.component[worst])} (threshold {math.sqrt(limit):.3g}, the "
                f"{extrapolation_level:g} chi-square quantile for {cm.y.shape[-1]} observed "
                f"values); the posterior is an extrapolation (see posterior.extrapolating)",
                ExtrapolationWarning, stacklevel=2)
        return TrajectoryPosterior(shape(traj), shape(var), cm.component.reshape(batch),
                                   shape(cm.probs), shape(cm.log_marginal), shape(w),
                                   partial(self._posterior_weight_covariance, cm, batch),
                                   partial(self._posterior_sample, cm, batch),
                                   maha2.sqrt().reshape(batch), extrapolating.reshape(batch),
                                   math.sqrt(limit))

    def _posterior_variance(self, cm: cond.MixtureConditioning, c: int) -> Tensor:
        """Per-step variance (T, D) of component c after conditioning: eq. (7) through eq. (3)."""
        red = cond.trajectory_variance_reduction(self.basis, cm.moments(c), self.num_channels)
        return (self.prior_var[c] - red).clamp_min(0)

    def _moment_matched(self, cm: cond.MixtureConditioning) -> tuple[Tensor, Tensor, Tensor]:
        """Mean weights (n, P), mean (n, T, D) and variance (n, T, D) of the posterior mixture,
        every component weighted by p(d | y)."""
        rows = torch.arange(cm.y.shape[0], device=cm.y.device)
        ws = [cm.posterior_mean(c, rows) for c in range(self.n_components)]
        w_all = torch.stack(ws, 1)                                             # (n, C, P)
        traj_all = torch.stack([self.mean_trajectory(w) for w in ws], 1)       # (n, C, T, D)
        var_all = torch.stack([self._posterior_variance(cm, c)
                               for c in range(self.n_components)])             # (C, T, D)
        pw = cm.probs[..., None, None]
        traj = (pw * traj_all).sum(1)
        var = ((pw * (var_all + traj_all ** 2)).sum(1) - traj ** 2).clamp_min(0)
        return (cm.probs[..., None] * w_all).sum(1), traj, var

    def _posterior_weight_covariance(self, cm: cond.MixtureConditioning, batch: tuple
                                     ) -> Tensor:
        """Dense Sigma_new (*b, P, P) of eq. (7) on every observation's component d*."""
        covs = [cond.posterior_covariance(self.factor, self.core[c], self.sigma2, cm.moments(c))
                for c in cm.component.tolist()]
        return torch.stack(covs).reshape(*batch, *covs[0].shape)

    def _posterior_sample(self, cm: cond.MixtureConditioning, batch: tuple, k: int,
                          generator: torch.Generator | None = None) -> Tensor:
        """k trajectories (k, *b, T, D) from the posterior of every observation's component d*,
        by Matheron's rule: a prior draw moved by the gain times the innovation of a noisy
        draw of the observation is an exact posterior draw."""
        out = []
        for i, c in enumerate(cm.component.tolist()):
            mom = cm.moments(c)
            w0 = self._sample_weights(torch.full((k,), c, device=cm.y.device), generator)
            eps = torch.randn(k, cm.obs.size, generator=generator, device=w0.device,
                              dtype=w0.dtype) * cm.obs.noise_diag().sqrt()
            shifted = cond.Conditioned(mom.cross, mom.chol, cm.obs.project_mean(w0) + eps)
            out.append(self.mean_trajectory(cond.posterior_mean(w0, shifted, cm.y[i])))
        draws = torch.stack(out, 1)                                            # (k, n, T, D)
        return self.to_raw(draws).reshape(k, *batch, *draws.shape[-2:])

    def forward(self, tactile: Tensor, at: int | Sequence[int] = -1) -> Tensor:
        """Posterior mean trajectory (…, T, D) for desired tactile states: an nn.Module face."""
        return self.condition({"tactile": tactile}, at=at).mean
