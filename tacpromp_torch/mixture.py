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
from . import frames
from .basis import fit_weights, gaussian_basis, phase, resample, trajectories_from_weights
from .context import ContextSpec, SharedMarginalEM, standardiser
from .em import COV_MODELS, GMM, EMSettings, EMState, component_log_prob
from .layout import ChannelLayout
from .orientation import make_continuous, make_sign_consistent, normalize
from .posterior import TrajectoryPosterior
from .scaling import fit_minmax

_FITTED = ("offset", "scale", "quat_ref", "mean", "factor", "core", "sigma2", "log_weights")
LOCALISED_MAX_BYTES = 4 << 30   # the dense covariances localised() may hold (4 GiB)
_DERIVED = ("prior_var",)   # in checkpoints of earlier versions; recomputed, so ignored on load
_CONTEXT_FITTED = ("ctx_offset", "ctx_scale")
INITS = ("both", "weights")
ARM_FRAMES = ("world", "object", "start_object")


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


def _all_finite(x: Tensor) -> bool:
    """No NaN or inf in x: a finite sum proves it (any NaN or inf makes the sum non-finite);
    an overflowing sum of finite values falls back to the element-wise check."""
    return bool(torch.isfinite(x.sum())) or bool(torch.isfinite(x).all())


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
                demos.shape[1] >= 2 and _all_finite(demos):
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
        out.append(d)
    same = len({(d.dtype, d.device) for d in out}) == 1
    if same and _all_finite(torch.cat(out)):                    # one check for all demos
        return out
    for i, d in enumerate(out):
        if not bool(torch.isfinite(d).all()):
            bad = (~torch.isfinite(d)).nonzero()[0].tolist()
            raise ValueError(f"demo {i} holds NaN or inf (first at step {bad[0]}, channel "
                             f"{bad[1]})")
    return out


class SignChain:
    """The signs of whole demos of :func:`orientation.make_sign_consistent` without a
    reference, over demos given in any number of batches: the first demo's final quaternion
    takes w >= 0, each later one the sign that agrees with the most similar (largest |dot|)
    aligned final quaternion before it. ``aligned()``: those (N, 4)."""

    def __init__(self):
        self._aligned = np.empty((64, 4))
        self.n = 0

    def extend(self, finals: Tensor) -> Tensor:
        """Signs (n,) of the next demos, from their final quaternions (n, 4)."""
        f = finals.detach().to("cpu", torch.float64).numpy()
        out = np.empty(len(f))
        for i, q in enumerate(f):
            if self.n == self._aligned.shape[0]:
                self._aligned = np.concatenate([self._aligned, np.empty_like(self._aligned)])
            if self.n == 0:
                sign = -1.0 if q[0] < 0 else 1.0
            else:
                d = self._aligned[:self.n] @ q
                sign = -1.0 if d[np.abs(d).argmax()] < 0 else 1.0
            out[i] = sign
            self._aligned[self.n] = q * sign
            self.n += 1
        return torch.from_numpy(out).to(finals.device)

    def aligned(self) -> Tensor:
        return torch.from_numpy(self._aligned[:self.n].copy())


def resample_demos(demos: list[Tensor], num_steps: int) -> Tensor:
    """:func:`basis.resample` of validated demos in float64, batched: one gather for all demos
    (the same positions, ``torch.linspace`` per distinct length, and the same arithmetic)."""
    if all(d.shape[0] == num_steps for d in demos):
        out = torch.stack(demos)
        return out if out.dtype == torch.float64 else out.to(torch.float64)
    device = demos[0].device
    lengths = [d.shape[0] for d in demos]
    rows = {n: torch.linspace(0.0, n - 1, num_steps, device=device, dtype=torch.float64)
            for n in sorted(set(lengths))}
    pos = torch.stack([rows[n] for n in lengths])                            # (N, T)
    size = torch.tensor(lengths, device=device)
    lo = torch.minimum(pos.floor().long(), (size - 2)[:, None])
    frac = (pos - lo)[..., None]
    start = torch.cumsum(size, 0) - size
    flat = torch.cat(demos)
    if flat.dtype != torch.float64:
        flat = flat.to(torch.float64)
    at = (lo + start[:, None]).reshape(-1)
    shape = (len(demos), num_steps, flat.shape[1])
    below = flat.index_select(0, at).view(shape)
    above = flat.index_select(0, at + 1).view(shape)
    return below.mul_(1 - frac).add_(above.mul_(frac))     # below (1 - frac) + above frac


def weight_span(centred: Tensor, max_rank: int | None = None
                ) -> tuple[Tensor, Tensor, Tensor | None]:
    """Orthonormal basis U (P, r) of the row span of centred weights (N, P), the variance per
    dimension of what a rank limit discards (0 when r is the full rank), and the coordinates
    z = centred U (N, r) where the SVD gives them (None from the randomised one).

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
        return vh.T.contiguous(), extra, None
    if n < p:   # the same factors from the tall transpose, which LAPACK does 2x faster here
        v, s, uh = torch.linalg.svd(centred.T, full_matrices=False)
        vh, u = v.T, uh.T
    else:
        u, s, vh = torch.linalg.svd(centred, full_matrices=False)
    tol = s.max().clamp_min(1e-300) * max(centred.shape) * torch.finfo(centred.dtype).eps
    rank = int((s > tol).sum())
    r = rank if max_rank is None else min(rank, max_rank)
    extra = (s[r:rank] ** 2).sum() / (n * max(p - r, 1))
    if r == 0:  # every demo identical: keep one direction so shapes stay valid
        u = torch.zeros(p, 1, dtype=centred.dtype, device=centred.device)
        u[0, 0] = 1.0
        return u, extra, None
    # z = centred U = L S (L: the left singular vectors): no (N, P) x (P, r) product
    return vh[:r].T.contiguous(), extra, u[:, :r] * s[:r]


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

    raw: Tensor | None          # (N, T, D) resampled, sign-consistent, raw units (None:
                                # a streamed fit, :meth:`TacProMPMixture.fit_stream`)
    span: WeightSpan            # their weights in span coordinates
    features: Tensor | None     # (N, f) what seeds half the EM restarts
    device: torch.device        # of the demonstrations: the fitted model's device and dtype
    dtype: torch.dtype
    frame_index: Tensor | None = None   # (N,) long: each demo's frame object (arm_frame="object")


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
        context: static per-demo context groups ``{name: size}``, e.g. ``{"object": 3}`` for an
            object's measured planar pose (x [m], y [m], yaw [rad]); None (default): no context.
            The context, standardised over the training demos, is appended to every weight
            vector and modelled jointly with it in every component (see ``context.py``); the
            weight span is extended by the context axes themselves, so the context's covariance
            is the components' (shrunk) covariance, never the isotropic ``sigma2`` of unvisited
            weight directions. ``fit`` and ``responsibilities`` then need the demos' context.
        context_noise: measurement variance per context group in raw units^2 (one number, or one
            per value of the group), like the per-group ``noise`` of eq. (7) (default 1e-6).
        arm_frame: ``"world"`` (default): the arm group as recorded; ``"object"``: the arm pose
            (position + quaternion, the orientation group of 7 channels) is modelled relative to
            a frame that blends from the world frame at the start to the frame of the object
            given by ``frame_context`` at the grasp (``frames.py``); the posterior is mapped back
            to the world with the observed (else the inferred) context. ``"start_object"``: the
            same, but the frame's origin blends from the robot's start position instead of the
            world origin: the start position is a frame (taken from the arm observed at step 0,
            else the demos' mean start ``start_mean``), not evidence the weights regress on.
        frame_context: the context group holding the frame's planar pose(s) (x, y, yaw [rad];
            yaw continuous over the demos, i.e. not wrapping at +-pi within the data),
            3 values per object, or a list of such groups (their objects in that order); with
            several objects (3 M values) each demo takes the object nearest (in x, y) to its
            final arm position, and each component the object most of its demos took
            (``frame_object``). Default: the only context group.
        frame_ramp: (start, end) phases over which the frame blends from world to object
            (a smoothstep; default (0, 0.4): the transit of the demonstrations ends at phase
            0.3-0.5, the approach and the grasp follow in the object frame).
        shared_marginal: observations that do not depend on which interaction takes place,
            e.g. the placements of the objects (context groups) or the robot's start state
            (channel groups, meaning their values at the first step: ``["arm", "hand"]``).
            Their joint marginal is then one Gaussian shared by all components (that of the
            training demos, with ``reg``), while each component keeps its own conditional of
            everything else given them: a mixture of linear-Gaussian experts on those inputs,
            fitted by EM with the tie after every M-step (``context.SharedMarginalEM``). In
            eq. (10) they cancel from the marginal likelihood, entering only through
            p(other observations | them, d); they still condition the weights (eq. 7).
            None (default): every component has its own marginal of everything.
        independent: observations left out of the component choice (eq. 10) by default: the
            context groups named, and the channel groups named where observed at the first
            step (the start state). The component is then chosen by the marginal likelihood of
            the other observations (p(d | y_rest), exact when the left-out ones are
            independent of the interaction given the rest) and conditioned on everything.
            ``condition(select=...)`` overrides it. None (default): everything observed
            chooses.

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
                 scale_range: Sequence[float] = (0.0, 1.0),
                 context: Mapping[str, int] | None = None, context_noise: Mapping | None = None,
                 arm_frame: str = "world", frame_context: str | Sequence[str] | None = None,
                 frame_ramp: Sequence[float] = (0.0, 0.4),
                 shared_marginal: Sequence[str] | None = None,
                 independent: Sequence[str] | None = None):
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
        self._init_context(context, context_noise, arm_frame, frame_context, frame_ramp)
        self.shared_marginal = self._group_names(shared_marginal, "shared_marginal")
        self.independent = self._group_names(independent, "independent")
        self.register_buffer("basis", gaussian_basis(phase(num_steps), num_basis, basis_width),
                             persistent=False)
        self.register_buffer("noise_var", self.layout.noise_vector(), persistent=False)
        if self._framed:
            self.register_buffer("frame_alpha", frames.ramp(phase(num_steps), *self.frame_ramp),
                                 persistent=False)
        for name in self._fitted:
            self.register_buffer(name, torch.empty(0, dtype=torch.float64))
        self.history_: list[float] = []      # mean log-likelihood per EM iteration
        self.n_iter_ = 0
        self.log_likelihood_: float | None = None

    def _init_context(self, context, context_noise, arm_frame, frame_context, frame_ramp):
        if context is None:
            if context_noise is not None:
                raise ValueError("context_noise given to a model without context: pass "
                                 "context={group: size} too")
            self.context_spec = None
        else:
            self.context_spec = ContextSpec(context, context_noise)
        if arm_frame not in ARM_FRAMES:
            raise ValueError(f"arm_frame must be one of {ARM_FRAMES}, got {arm_frame!r}")
        self.arm_frame = arm_frame
        self._framed = arm_frame != "world"
        if isinstance(frame_ramp, str) or not isinstance(frame_ramp, (list, tuple)) or \
                len(frame_ramp) != 2 or not all(_is_real(v) for v in frame_ramp) or \
                not 0 <= frame_ramp[0] < frame_ramp[1] <= 1:
            raise ValueError(f"frame_ramp must be two phases (start, end) with 0 <= start < end "
                             f"<= 1, got {frame_ramp!r}")
        self.frame_ramp = (float(frame_ramp[0]), float(frame_ramp[1]))
        if arm_frame == "world":
            if frame_context is not None:
                raise ValueError("frame_context is used only with arm_frame='object' or "
                                 "'start_object'")
            self.frame_context = None
        else:
            if self.context_spec is None:
                raise ValueError(f"arm_frame={arm_frame!r} needs a context holding the object "
                                 f"pose: pass context={{'object': 3}} (x, y, yaw)")
            if frame_context is None:
                if len(self.context_spec.sizes) != 1:
                    raise ValueError(f"arm_frame={arm_frame!r} with several context groups "
                                     f"{list(self.context_spec.sizes)}: name the one holding "
                                     f"the object pose(s) with frame_context=")
                frame_context = next(iter(self.context_spec.sizes))
            names = [frame_context] if isinstance(frame_context, str) else frame_context
            if not isinstance(names, (list, tuple)) or not names or \
                    not all(isinstance(g, str) for g in names) or len(set(names)) != len(names):
                raise ValueError(f"frame_context must be a context group name or a list of "
                                 f"distinct ones, got {frame_context!r}")
            self._frame_idx = []
            for g in names:
                size = self.context_spec.sizes.get(g)
                if size is None:
                    raise ValueError(f"frame_context {g!r} is not a context group; the "
                                     f"context has {list(self.context_spec.sizes)}")
                if size % 3:
                    raise ValueError(f"frame_context {g!r} has {size} values; it must hold "
                                     f"planar poses (x, y, yaw), 3 values per object")
                self._frame_idx += self.context_spec.indices(g)
            self.n_frame_objects = len(self._frame_idx) // 3
            frame_context = frame_context if isinstance(frame_context, str) else list(names)
            if self.orientation is None or len(self.layout.channels(self.orientation)) != 7:
                raise ValueError(f"arm_frame={arm_frame!r} needs an orientation group of 7 "
                                 f"channels (position then quaternion wxyz), e.g. 'arm'")
            self.frame_context = frame_context
        fitted = _FITTED
        if self.context_spec is not None:
            fitted = fitted + _CONTEXT_FITTED
        if self._framed:
            fitted = fitted + ("frame_object",)
        if self.arm_frame == "start_object":
            fitted = fitted + ("start_mean",)
        self._fitted = fitted

    def _group_names(self, names, what: str) -> tuple[str, ...]:
        """Validated context / channel group names of ``shared_marginal`` or ``independent``."""
        if names is None:
            return ()
        if isinstance(names, str) or not isinstance(names, (list, tuple)) or not names or \
                not all(isinstance(g, str) for g in names) or len(set(names)) != len(names):
            raise ValueError(f"{what} must be a non-empty list of distinct group names, got "
                             f"{names!r}")
        ctx = {} if self.context_spec is None else self.context_spec.sizes
        for g in names:
            if g in ctx and g in self.layout.sizes:
                raise ValueError(f"{what} {g!r} names both a context group and a channel "
                                 f"group; rename one")
            if g not in ctx and g not in self.layout.sizes:
                raise ValueError(f"{what} {g!r} is neither a context group ({list(ctx)}) nor a "
                                 f"channel group ({list(self.layout.sizes)})")
        return tuple(names)

    def _shared_map(self, factor: Tensor) -> Tensor:
        """L (q, r): the shared-marginal values as a linear map of the span coordinates z
        (w = mu_0 + U z, U = ``factor`` (P + c, r)): context groups' standardised values, and
        channel groups' normalised values at the first step (Psi_0 w)."""
        k, p = self.num_basis, self.num_weights
        rows = []
        for g in self.shared_marginal:
            if self.context_spec is not None and g in self.context_spec.sizes:
                rows.append(factor[[p + i for i in self.context_spec.indices(g)]])
            else:
                u = factor[:p].reshape(self.num_channels, k, -1)[self.layout.channels(g)]
                rows.append(torch.einsum("k,ckr->cr", self.basis[0].to(factor), u))
        return torch.cat(rows)

    # ------------------------------------------------------------------ bookkeeping
    @property
    def num_channels(self) -> int:
        return self.layout.num_channels

    @property
    def num_weights(self) -> int:
        """P = D K, the trajectory weights of eq. (4) (the context, if any, follows them)."""
        return self.layout.num_channels * self.num_basis

    @property
    def context_size(self) -> int:
        """c, the number of context values appended to every weight vector (0: no context)."""
        return 0 if self.context_spec is None else self.context_spec.size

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
        if self.context_spec is not None:
            cfg["context"], cfg["context_noise"] = self.context_spec.config()
        if self.arm_frame != "world":
            cfg.update(arm_frame=self.arm_frame, frame_context=self.frame_context,
                       frame_ramp=list(self.frame_ramp))
        if self.shared_marginal:
            cfg["shared_marginal"] = list(self.shared_marginal)
        if self.independent:
            cfg["independent"] = list(self.independent)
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
        missing = [k for k in self._fitted if k not in state]
        extra = sorted(set(state) - set(self._fitted) - set(_DERIVED))
        if missing or extra:
            raise ValueError(f"{where}: " + "; ".join(
                ([f"missing keys {missing}"] if missing else []) +
                ([f"unexpected keys {extra}"] if extra else [])))
        for k in self._fitted:
            v = state[k]
            if not isinstance(v, Tensor) or not v.is_floating_point():
                raise ValueError(f"{where}: {k!r} must be a floating-point tensor, got "
                                 f"{getattr(v, 'dtype', type(v).__name__)}")
            if not bool(torch.isfinite(v).all()):
                raise ValueError(f"{where}: {k!r} holds NaN or inf")
        d, k_basis, t = self.num_channels, self.num_basis, self.num_steps
        p = d * k_basis + self.context_size
        c = state["log_weights"].shape[0] if state["log_weights"].ndim == 1 else -1
        r = state["factor"].shape[-1] if state["factor"].ndim == 2 else -1
        want = {"offset": (d,), "scale": (d,), "mean": (c, p), "factor": (p, r),
                "core": (c, r, r), "sigma2": (), "log_weights": (c,)}
        if self.context_spec is not None:
            want.update(ctx_offset=(self.context_size,), ctx_scale=(self.context_size,))
        if self._framed:
            want["frame_object"] = (c,)
        if self.arm_frame == "start_object":
            want["start_mean"] = (3,)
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
        if self.context_spec is not None and not bool((state["ctx_scale"] > 0).all()):
            raise ValueError(f"{where}: 'ctx_scale' must be positive")
        if self._framed:
            fo = state["frame_object"]
            m = self.n_frame_objects
            if not bool(((fo == fo.round()) & (fo >= 0) & (fo < m)).all()):
                raise ValueError(f"{where}: 'frame_object' must hold object indices 0 .. {m - 1}")
        _, info = torch.linalg.cholesky_ex(state["core"].to(torch.float64))
        if bool((info != 0).any()):
            raise ValueError(f"{where}: 'core' (the component covariances) is not positive "
                             f"definite")

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        for name in _DERIVED:       # derived from the others (see prior_var)
            state_dict.pop(prefix + name, None)
        # Fitted buffers have data-dependent shapes: take them from the checkpoint.
        for name in self._fitted:
            key = prefix + name
            if key in state_dict:
                ref = getattr(self, name)
                setattr(self, name, torch.empty_like(state_dict[key], device=ref.device))
        weights = state_dict.get(prefix + "log_weights")
        if weights is not None and weights.numel() > 0:   # an unfitted state keeps its config
            self.n_components = weights.shape[0]
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    # ------------------------------------------------------------------ preprocessing
    def preprocess(self, demos, fit: bool = False, context=None) -> tuple[Tensor, Tensor]:
        """Demos -> (raw, normalised) trajectories (N, T, D) in float64.

        ``raw`` is resampled to T phase steps with sign-consistent quaternions (the ground truth
        that predictions are scored against); ``normalised`` has eq. (13) applied. With
        ``fit=True`` the quaternion reference and the min-max scaler are fit on these demos.
        With ``arm_frame="object"`` / ``"start_object"`` the demos' ``context`` (raw, see
        :meth:`fit`) is needed:
        ``normalised`` then holds the arm relative to the blended frame, ``raw`` stays in the world.
        """
        return self._preprocess(as_demo_list(demos, self.num_channels), fit, context)

    def _preprocess(self, demos: list[Tensor], fit: bool = False, context=None
                    ) -> tuple[Tensor, Tensor]:
        """:meth:`preprocess` of validated demos (:func:`as_demo_list`)."""
        traj = resample_demos(demos, self.num_steps)
        if self._framed:
            raw_ctx = self.context_spec.stack(context, traj.shape[0], device=traj.device)
            poses, _ = self._demo_frames(traj, raw_ctx)
            chans = self.layout.channels(self.orientation)
            if self.arm_frame == "start_object":      # each demo's frame starts at its start
                poses = torch.cat([poses, traj[:, 0, chans[:3]]], -1)
            traj = traj.clone()
            alpha = self.frame_alpha.to(traj)
            traj[..., chans] = frames.to_frame(traj[..., chans], poses[:, None, :], alpha)
        if self._quat:
            quat = self._quat_index()
            q = traj[..., quat]
            err = (q.norm(dim=-1) - 1).abs().mean()
            if float(err) > 0.05:
                raise ValueError(f"channels {self._quat} of group {self.orientation!r} are not "
                                 f"unit quaternions (mean | |q| - 1 | = {float(err):.3f}); if "
                                 f"that group holds joint angles, pass orientation=None "
                                 f"(train.py: data.arm=joints)")
            ref = None if fit or self.quat_ref.numel() == 0 else self.quat_ref.to(q)
            if ref is None:     # make_sign_consistent(q) with the sequential rule in numpy
                q = make_continuous(q)
                signs = SignChain()
                q = q * signs.extend(q[:, -1]).to(q)[:, None, None]
                finals = q[:, -1]
            else:
                q, finals = make_sign_consistent(q, ref)
            traj[..., quat] = q           # traj is resample_demos' own (a new tensor)
            if fit:
                self.quat_ref = finals.clone()
        if fit:
            chans = [c for g in self.scale_groups for c in self.layout.channels(g)]
            self.offset, self.scale = fit_minmax(traj, chans, value_range=self.scale_range)
        offset, scale = self.offset.to(traj), self.scale.to(traj)
        normalised = torch.sub(traj, offset).div_(scale)
        if self._framed:
            chans = self.layout.channels(self.orientation)
            traj = traj.clone()
            traj[..., chans] = frames.from_frame(traj[..., chans], poses[:, None, :],
                                                 self.frame_alpha.to(traj))
        return traj, normalised

    def _quat_index(self):
        """The quaternion channels as a slice when they are consecutive (a view, no copy)."""
        q = self._quat
        return slice(q[0], q[-1] + 1) if q == list(range(q[0], q[-1] + 1)) else q

    def _demo_frames(self, traj: Tensor, raw_ctx: Tensor) -> tuple[Tensor, Tensor]:
        """Each demo's frame pose (N, 3) and frame object (N,) long: of the frame context's
        objects, the one nearest (x, y) to the demo's final arm position."""
        poses = raw_ctx[:, self._frame_idx].reshape(raw_ctx.shape[0], -1, 3)  # (N, M, 3)
        final = traj[:, -1, self.layout.channels(self.orientation)[:3]]
        index = frames.nearest_object(final, poses)
        return poses[torch.arange(poses.shape[0], device=poses.device), index], index

    def standardise_context(self, raw_ctx: Tensor) -> Tensor:
        """Raw context (..., c) -> the standardised values appended to the weights."""
        return (raw_ctx - self.ctx_offset.to(raw_ctx)) / self.ctx_scale.to(raw_ctx)

    def extended_weights(self, demos, context=None) -> Tensor:
        """Weight vectors (N, P + c) of whole demonstrations: eq. (4) and the standardised
        context (what the mixture is fit on)."""
        self._require_fitted()
        if self.context_spec is None:
            if context is not None:
                raise ValueError("context given to a model without context")
            _, normalised = self.preprocess(demos)
            return self.weights(normalised.to(self.mean))
        demos = as_demo_list(demos, self.num_channels)
        raw_ctx = self.context_spec.stack(context, len(demos), device=self.mean.device)
        _, normalised = self._preprocess(demos, context=raw_ctx)
        w = self.weights(normalised.to(self.mean))
        return torch.cat([w, self.standardise_context(raw_ctx.to(self.mean))], -1)

    def weights(self, normalised: Tensor) -> Tensor:
        """Stacked weight vectors (N, D*K) of normalised trajectories (N, T, D), eq. (4)."""
        w = fit_weights(normalised, self.basis.to(normalised), self.ridge)
        return w.reshape(w.shape[0], -1)

    # ------------------------------------------------------------------ fitting
    def fit(self, demos, callback=None, *, context=None) -> "TacProMPMixture":
        """Fit on demonstrations: (N, T, D) or a list of (T_i, D) tensors, raw units.

        A model with context needs ``context``: a mapping {group: (N, size)} naming every group,
        or an (N, c) tensor in group order (raw units, e.g. metres and radians).

        ``callback(iteration, log_likelihood)`` is called after every EM iteration with the
        highest mean per-demo log-likelihood over the restarts. The model's device and dtype
        become those of the demonstrations.

        Example::

            from tacpromp_torch.synthetic import multimodal_demos
            demos, labels, _ = multimodal_demos(n_per_mode=10, n_modes=3)
            model = TacProMPMixture(3, seed=0).fit(demos)
            model.n_iter_, model.log_likelihood_, model.history_   # EM iterations, per-demo ll
        """
        data = self.prepare_fit(demos, context=context)
        const = data.span.const
        report = None if callback is None else \
            (lambda it, ll: callback(it, float(ll.max()) + const))
        return self.store_fit(data, self.start_em(data).run(report).result())

    def prepare_fit(self, demos, context=None) -> FitData:
        """Everything a fit needs before EM: the quaternion reference and the min-max scaling fit
        on ``demos`` (``preprocess(fit=True)``), the demos' weight span and the features that seed
        half the restarts; with context, its standardisation and the span extended by the
        context axes (see :meth:`span_with_context`). The model is float64 until
        :meth:`store_fit`."""
        demos = as_demo_list(demos, self.num_channels)
        need = max(2, self.n_components)
        if len(demos) < need:
            raise ValueError(f"{len(demos)} demonstrations for {self.n_components} components: "
                             f"need at least {need}")
        device, dtype = demos[0].device, demos[0].dtype
        if self.context_spec is None:
            if context is not None:
                raise ValueError("context given to a model without context: construct it with "
                                 "context={group: size}")
            self.to(device=device, dtype=torch.float64)
            raw, normalised = self._preprocess(demos, fit=True)
            span = self.span(self.weights(normalised))
            return FitData(raw, span, self.init_features(normalised), device, dtype)
        raw_ctx = self.context_spec.stack(context, len(demos), device=device)
        self.to(device=device, dtype=torch.float64)
        self.ctx_offset, self.ctx_scale = standardiser(raw_ctx)
        raw, normalised = self._preprocess(demos, fit=True, context=raw_ctx)
        span = self.span_with_context(self.weights(normalised), self.standardise_context(raw_ctx))
        index = self._demo_frames(raw, raw_ctx)[1] if self._framed else None
        return FitData(raw, span, self.init_features(normalised), device, dtype, index)

    def fit_stream(self, chunks, callback=None) -> "TacProMPMixture":
        """Fit on demonstrations streamed in chunks, never holding more than one chunk of
        trajectories: the same fit as :meth:`fit` on all of them (to rounding).

        ``chunks``: a re-iterable (it is read twice: a list, a :class:`data.DemoChunks` over a
        dataset on disk, or any object whose ``__iter__`` starts again) of chunks, each the
        ``demos`` of :meth:`fit` ((n, T, D) or a list of (T_i, D)) or a pair
        ``(demos, context)`` for a model with context. The first pass fits the quaternion
        signs (the same sequential rule as :meth:`fit`), the min-max scaling and the context's
        standardisation; the second computes the basis weights of each chunk into one (N, P)
        float64 array (8 N P bytes; the demos themselves, 8 N T D bytes, are never held at
        once; the span then needs about two more such arrays). The span (randomised above ``max_rank``) and EM then run as in
        :meth:`fit`. Not for ``arm_frame`` other than ``"world"``.

        Example::

            chunks = [demos[i:i + 500] for i in range(0, len(demos), 500)]
            model.fit_stream(chunks)                        # == model.fit(demos)
            model.fit_stream(DemoChunks("data/train", layout, chunk_size=500))
        """
        data = self.prepare_fit_stream(chunks)
        const = data.span.const
        report = None if callback is None else \
            (lambda it, ll: callback(it, float(ll.max()) + const))
        return self.store_fit(data, self.start_em(data).run(report).result())

    def _stream_items(self, chunks):
        """Validated chunks: (demos list, raw context (n, c) or None) per chunk."""
        for item in chunks:
            if isinstance(item, tuple):
                if len(item) != 2:
                    raise ValueError(f"a chunk pair must be (demos, context), got {len(item)} "
                                     f"items")
                demos, ctx = item
            else:
                demos, ctx = item, None
            demos = as_demo_list(demos, self.num_channels)
            if self.context_spec is None:
                if ctx is not None:
                    raise ValueError("context given to a model without context: construct it "
                                     "with context={group: size}")
                yield demos, None
            else:
                yield demos, self.context_spec.stack(ctx, len(demos), device=demos[0].device)

    def prepare_fit_stream(self, chunks) -> FitData:
        """:meth:`prepare_fit` of demonstrations streamed in chunks (see :meth:`fit_stream`);
        ``FitData.raw`` is None (the trajectories are not kept)."""
        if iter(chunks) is chunks:
            raise ValueError("fit_stream reads the chunks twice: pass a re-iterable (a list, a "
                             "DemoChunks, an object whose __iter__ starts again), not an "
                             "iterator or generator")
        if self._framed:
            raise ValueError(f"fit_stream does not support arm_frame={self.arm_frame!r} (the "
                             f"frame needs every demo's trajectory); use fit")
        chans = [c for g in self.scale_groups for c in self.layout.channels(g)]
        # pass 1: count, quaternion signs (sequential, as make_sign_consistent), min and max
        n, lo, hi, signs, ctxs, quat_err = 0, None, None, [], [], 0.0
        device = dtype = None
        chain = SignChain()
        for demos, raw_ctx in self._stream_items(chunks):
            if device is None:
                device, dtype = demos[0].device, demos[0].dtype
                self.to(device=device, dtype=torch.float64)
            traj = resample_demos(demos, self.num_steps)
            if self._quat:
                q = make_continuous(traj[..., self._quat])
                quat_err += float((q.norm(dim=-1) - 1).abs().sum())
                sign = chain.extend(q[:, -1]).to(q)
                signs.append(sign)
                traj = traj.clone()
                traj[..., self._quat] = q * sign[:, None, None]
            if chans:
                flat = traj[..., chans].reshape(-1, len(chans))
                c_lo, c_hi = flat.min(0).values, flat.max(0).values
                lo = c_lo if lo is None else torch.minimum(lo, c_lo)
                hi = c_hi if hi is None else torch.maximum(hi, c_hi)
            if raw_ctx is not None:
                ctxs.append(raw_ctx.to(torch.float64))
            n += len(demos)
        if device is None:
            raise ValueError("no demonstrations given")
        need = max(2, self.n_components)
        if n < need:
            raise ValueError(f"{n} demonstrations for {self.n_components} components: need at "
                             f"least {need}")
        if self._quat:
            err = quat_err / (n * self.num_steps)
            if err > 0.05:
                raise ValueError(f"channels {self._quat} of group {self.orientation!r} are not "
                                 f"unit quaternions (mean | |q| - 1 | = {err:.3f}); if that "
                                 f"group holds joint angles, pass orientation=None")
            self.quat_ref = chain.aligned().to(device)
        d = self.num_channels
        bounds = torch.zeros(1, 2, d, dtype=torch.float64, device=device)
        if chans:          # fit_minmax of the two rows (min, max): the scaler of all demos
            bounds[0, 0, chans], bounds[0, 1, chans] = lo, hi
        self.offset, self.scale = fit_minmax(bounds, chans, value_range=self.scale_range)
        raw_ctx = None
        if self.context_spec is not None:
            raw_ctx = torch.cat(ctxs)
            self.ctx_offset, self.ctx_scale = standardiser(raw_ctx)
        # pass 2: the basis weights (and final states) of every chunk
        w = torch.empty(n, self.num_weights, dtype=torch.float64, device=device)
        final = torch.empty(n, d, dtype=torch.float64, device=device)
        start = 0
        for j, (demos, _) in enumerate(self._stream_items(chunks)):
            rows = slice(start, start + len(demos))
            if rows.stop > n:
                raise ValueError("the chunks changed between the two passes (more demos)")
            traj = resample_demos(demos, self.num_steps)
            if self._quat:
                traj = traj.clone()
                traj[..., self._quat] = make_continuous(traj[..., self._quat]) * \
                    signs[j][:, None, None]
            normalised = (traj - self.offset) / self.scale
            w[rows] = self.weights(normalised)
            final[rows] = normalised[:, -1, :]
            start = rows.stop
        if start != n:
            raise ValueError("the chunks changed between the two passes (fewer demos)")
        if raw_ctx is None:
            span = self.span(w)
        else:
            span = self.span_with_context(w, self.standardise_context(raw_ctx))
        del w
        return FitData(None, span, self._final_features(final), device, dtype)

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
        settings = self.em_settings(n_components)
        if self.shared_marginal:
            if mask is not None:
                raise ValueError("a model with shared_marginal fits on all its demos (the "
                                 "shared marginal is theirs): no mask")
            settings = self.shared_settings(data, settings)
        state = EMState(settings).start(
            z, mask, n_init=self.n_init, seed=self.seed, features=feats, init_resp=init_resp)
        if self.shared_marginal:      # the first M-step of k-means starts bypasses settings
            tied = settings.tie(GMM(state.log_weights, state.means, state.covs))
            state.means, state.covs = tied.means, tied.covs
        return state

    def shared_settings(self, data: FitData, settings: EMSettings) -> SharedMarginalEM:
        """``settings`` whose M-step ties the marginal of the ``shared_marginal`` values to that
        of the demos: their mean and (population) covariance, plus the ``reg`` loading every
        component's covariance has (so one component is fitted as without the tie)."""
        lin = self._shared_map(data.span.factor)
        x = data.span.z @ lin.T                                              # (N, q)
        mean = x.mean(0)
        cov = (x - mean).T @ (x - mean) / x.shape[0] + settings.reg * lin @ lin.T
        return SharedMarginalEM(*(getattr(settings, f) for f in (
            "n_components", "cov_model", "reg", "kappa", "tol", "max_iter")),
            lin=lin, target_mean=mean, target_cov=0.5 * (cov + cov.T))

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
        if self.arm_frame == "start_object":
            self.start_mean = data.raw[:, 0, self.layout.channels(self.orientation)[:3]].mean(0)
        if self._framed:
            # each component's frame object: the one most of its demos (by responsibility) took
            logp = component_log_prob(span.z[None], gmm.means, gmm.covs)[0] + self.log_weights
            resp = torch.softmax(logp, -1)                                       # (N, C)
            m = self.n_frame_objects
            votes = resp.T @ torch.nn.functional.one_hot(data.frame_index, m).to(resp)
            self.frame_object = votes.argmax(-1).to(resp)
        self.history_ = (gmm.history[:, 0] + span.const).tolist()
        self.n_iter_ = gmm.n_iter
        self.log_likelihood_ = float(gmm.log_likelihood[0]) + span.const
        return self.to(device=data.device, dtype=data.dtype)

    def span(self, w: Tensor) -> WeightSpan:
        """Coordinates of weights (N, P) in their span (exact up to ``max_rank``)."""
        mu0 = w.mean(0)
        centred = w - mu0
        factor, extra, z = weight_span(centred, self.max_rank)
        if z is None:
            z = centred @ factor
        sigma2 = self.reg + float(extra)
        resid = float(((centred ** 2).sum(-1) - (z ** 2).sum(-1)).clamp_min(0).mean())
        p, r = factor.shape
        const = -0.5 * (p - r) * math.log(2 * math.pi * sigma2) - 0.5 * resid / sigma2
        return WeightSpan(mu0, factor, z, torch.tensor(sigma2, dtype=w.dtype, device=w.device),
                          const)

    def span_with_context(self, w: Tensor, ctx: Tensor) -> WeightSpan:
        """The span of weights (N, P) (:meth:`span`, unchanged) extended by the axes of the
        standardised context ctx (N, c): U_ext = blockdiag(U, I_c), z_ext = [z, ctx - mean].

        The context axes are always in the span, so the context's covariance (and its
        correlation with the weights) is what EM fits in every component, shrinkage and ``reg``
        included, and never the ``sigma2`` of weight directions no demo visits (with N <= P
        the joint span of [w, ctx] would generally not contain the context axes); the part
        outside the span is that of the weights alone, so ``sigma2`` and ``const`` are the
        same as without context.
        """
        base = self.span(w)
        p, r = base.factor.shape
        c = ctx.shape[1]
        factor = torch.zeros(p + c, r + c, dtype=w.dtype, device=w.device)
        factor[:p, :r] = base.factor
        factor[p:, r:] = torch.eye(c, dtype=w.dtype, device=w.device)
        mu_c = ctx.mean(0)
        return WeightSpan(torch.cat([base.mu0, mu_c]), factor,
                          torch.cat([base.z, ctx - mu_c], -1), base.sigma2, base.const)

    def init_features(self, normalised: Tensor) -> Tensor | None:
        """Standardised final states (N, D) of normalised demos, seeding half the EM starts."""
        return self._final_features(normalised[:, -1, :])

    def _final_features(self, final: Tensor) -> Tensor | None:
        if self.init != "both":
            return None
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
        """Psi w of eq. (3): normalised weight vectors (..., P) -> trajectories (..., T, D).
        Extended vectors (..., P + c) are taken as their first P entries."""
        if w.shape[-1] != self.num_weights:
            w = w[..., :self.num_weights]
        w = w.reshape(*w.shape[:-1], self.num_channels, self.num_basis)
        return trajectories_from_weights(w, self.basis.to(w))

    def trajectory_distribution(self) -> tuple[Tensor, Tensor]:
        """Prior mean and per-step variance of every component, eq. (3): (n_components, T, D).
        With ``arm_frame="object"`` the arm is mapped to the world with each component's mean
        context (see :meth:`condition` for the variance)."""
        self._require_fitted()
        if not self._framed:
            return self.to_raw(self.mean_trajectory(self.mean), self.prior_var)
        comps = torch.arange(self.n_components, device=self.mean.device)
        pose = self._with_start(self._frame_pose(self.raw_context(self.mean), comps))
        cross = self._arm_prior_cross()
        return self._to_world(self.mean_trajectory(self.mean), self.prior_var, pose, cross)

    def localised(self, half_width: float, *, context_phase: float = 1.0
                  ) -> "TacProMPMixture":
        """A copy of this fitted model whose component covariances are localised in phase
        (:mod:`tacpromp_torch.localisation`): Sigma_d becomes taper * Sigma_d, the taper a
        Gaspari-Cohn correlation of the phase distance between the weights' basis centres
        (1 at 0, 5/24 at ``half_width``, 0 from ``2 * half_width`` on). Correlations between
        distant phases, which a component estimated from a few demos holds mostly as sampling
        noise, are removed: conditioned on the start state at step 0, the localised model
        leaves the grasp at the end as the touch alone puts it (where the basis functions that
        the two steps read lie more than ``2 * half_width`` apart in phase). Means, mixture
        weights and every variance stay as fitted.

        The copy holds each component's covariance densely, (C, P, P) in the identity span
        (8 C P^2 bytes in float64: 219 MB for 15 components at the paper's P = 1350; more
        than ``LOCALISED_MAX_BYTES`` is refused with a ValueError), and conditions
        through the same code as the original (eq. 10 under the localised prior included). It
        is kept with the fitted state: asked again for the same arguments, the same copy is
        returned. A model with context: its context values are placed at phase
        ``context_phase`` (default 1, the grasp) of the taper (:func:`localisation.phase_taper`).
        Not for ``shared_marginal`` models."""
        from . import localisation as loc
        self._require_fitted()
        half_width = loc.check_half_width(half_width)
        if self.shared_marginal:
            raise ValueError("localised() is not for shared_marginal models (their components "
                             "share a marginal that a taper per component would break)")
        size = self.num_weights + self.context_size
        need = self.n_components * size ** 2 * self.mean.element_size()
        if need > LOCALISED_MAX_BYTES:
            raise ValueError(f"localised() would hold {self.n_components} dense {size}"
                             f" x {size} covariances ({need / 2 ** 30:.1f} GiB, above "
                             f"LOCALISED_MAX_BYTES = {LOCALISED_MAX_BYTES / 2 ** 30:.0f} GiB): "
                             f"fewer channels or basis functions, or no localisation")
        if isinstance(context_phase, bool) or not isinstance(context_phase, (int, float)):
            raise ValueError(f"context_phase must be a phase in [0, 1], got {context_phase!r}")

        def make():
            taper = loc.phase_taper(self.num_basis, self.num_channels, half_width,
                                    context_size=self.context_size, context_phase=context_phase,
                                    dtype=self.mean.dtype, device=self.mean.device)
            return self._localised(taper, half_width)
        return self._cached(("localised", half_width, float(context_phase)), make)

    def _localised(self, taper: Tensor, half_width: float) -> "TacProMPMixture":
        from . import localisation as loc
        p = taper.shape[0]
        covs = loc.localised_covariances(self.factor, self.core, self.sigma2, taper)
        new = type(self)(**self.config())
        new.load_state_dict(self.state_dict())
        new.factor = torch.eye(p, dtype=self.mean.dtype, device=self.mean.device)
        new.core = covs            # sigma2 stays: with U = I no direction lies outside the span
        new.localisation = half_width
        # the per-step prior variance from the channels' own blocks (the span formula would
        # read all of the P x P covariances for every step)
        prior_var = loc.block_diagonal_variance(self.basis.to(covs), covs, self.num_channels)
        new._cached("prior_var", lambda: prior_var)
        return new

    # ------------------------------------------------------------------ context and frames
    def raw_context(self, w: Tensor) -> Tensor:
        """The context part of extended weight vectors (..., P + c) in raw units (..., c)."""
        return w[..., self.num_weights:] * self.ctx_scale + self.ctx_offset

    def _with_start(self, pose: Tensor, start: Tensor | None = None) -> Tensor:
        """``arm_frame="start_object"``: the planar frame pose(s) (..., 3) with the start point
        (..., 3) appended (default: the demos' mean start); otherwise ``pose``."""
        if self.arm_frame != "start_object":
            return pose
        if start is None:
            start = self.start_mean.expand(*pose.shape[:-1], 3)
        pose, start = torch.broadcast_tensors(pose, start.to(pose))   # (B, 3) with (3,): batched
        return torch.cat([pose, start], -1)

    def _frame_pose(self, raw_ctx: Tensor, comp: Tensor) -> Tensor:
        """The planar frame pose (..., 3) of component(s) ``comp`` (...) given raw context
        (..., c): the pose of the component's frame object."""
        idx = self._cached("frame_index", lambda: torch.tensor(
            self._frame_idx, dtype=torch.long, device=self.mean.device))
        poses = raw_ctx.index_select(-1, idx).reshape(*raw_ctx.shape[:-1], -1, 3)  # (..., M, 3)
        j = self.frame_object[comp].long()
        return poses.gather(-2, j[..., None, None].expand(*j.shape, 1, 3))[..., 0, :]

    def _arm_pairs(self) -> tuple[list[int], list[int], Tensor]:
        """The channel pairs (a, b) that a rotation about z mixes: the position's (x, y) by the
        frame angle, the quaternion's (w, z) and (x, y) by half of it; and those factors."""
        ch = self.layout.channels(self.orientation)
        return [ch[0], ch[3], ch[4]], [ch[1], ch[6], ch[5]], self._cached("pair_factor", lambda: (
            torch.tensor([1.0, 0.5, 0.5], dtype=self.mean.dtype, device=self.mean.device)))

    def _cached(self, name: str, make):
        """``make()``, formed once per fitted state (a fit, a load or a move replaces the
        buffers, and with them the cache)."""
        buffers = self._buffers          # not five nn.Module.__getattr__ calls: on every call
        try:
            state = (buffers["mean"], buffers["factor"], buffers["core"], buffers["offset"],
                     buffers["scale"])
        except KeyError:
            state = (self.mean, self.factor, self.core, self.offset, self.scale)
        versions = tuple(t._version for t in state)
        cache = self.__dict__.get("_state_cache")
        if cache is None or cache[2] != versions or any(a is not b for a, b in zip(cache[0], state)):
            cache = (state, {}, versions)
            self.__dict__["_state_cache"] = cache
        if name not in cache[1]:
            cache[1][name] = make()
        return cache[1][name]

    def _layout(self, key: tuple, make):
        """``make()`` for an observation layout ``key`` (groups, steps, noise, context entries),
        kept for the most recent 32 layouts of this fitted state: the observation operator and,
        once conditioned on, its prepared :class:`MixtureConditioning` (every factorisation that
        does not depend on the targets)."""
        from collections import OrderedDict
        lru = self._cached("layouts", OrderedDict)
        if key in lru:
            lru.move_to_end(key)
            return lru[key]
        value = lru[key] = make()
        if len(lru) > 32:
            lru.popitem(last=False)
        return value

    def _conditioning(self, obs, y: Tensor) -> cond.MixtureConditioning:
        """Every component conditioned on the targets y (n, m) through ``obs``; what does not
        depend on y is prepared once per cached observation layout (:meth:`_layout`)."""
        prepared = getattr(obs, "_prepared", None)
        if prepared is None or prepared.means is not self.mean:
            prepared = cond.MixtureConditioning(self.mean, self.core, self.log_weights,
                                                self.factor, self.sigma2, obs, None,
                                                self._traj_factor())
            obs._prepared = prepared
        return prepared.with_targets(y)

    def _arm_prior_cross(self) -> Tensor:
        """Per-step prior covariance (C, T, 3) of the channel pairs of :meth:`_arm_pairs` of
        every component (model frame, normalised units); formed once per fitted state."""
        return self._cached("arm_prior_cross", self._make_arm_prior_cross)

    def _make_arm_prior_cross(self) -> Tensor:
        first, second, _ = self._arm_pairs()
        p, k = self.num_weights, self.num_basis
        basis = self.basis.to(self.mean)
        u = self.factor[:p].reshape(self.num_channels, k, -1)
        a = torch.einsum("tk,dkr->dtr", basis, u[first])                      # (3, T, r)
        b = torch.einsum("tk,dkr->dtr", basis, u[second])
        eye = torch.eye(self.core.shape[-1], dtype=a.dtype, device=a.device)
        inner = self.core - self.sigma2 * eye                                 # (C, r, r)
        # distinct channels: the isotropic sigma2 I adds nothing to their covariance
        return torch.stack([((a @ inner[c]) * b).sum(-1).T for c in range(inner.shape[0])])

    def _posterior_moments(self, cm: cond.MixtureConditioning, c: int) -> tuple[Tensor, Tensor]:
        """Per-step variance (T, D) and covariance (T, 3) of the pairs of :meth:`_arm_pairs`
        of component c after conditioning, model frame, normalised units."""
        q = cond.whitened_trajectories(self.basis.to(self.mean), cm.moments(c), self.num_channels)
        var = (self.prior_var[c] - (q ** 2).sum(-3).transpose(-1, -2)).clamp_min(0)
        first, second, _ = self._arm_pairs()
        cross = self._arm_prior_cross()[c] - (q[:, first] * q[:, second]).sum(0).T
        return var, cross

    def _frame_moments(self, cm: cond.MixtureConditioning, c: int) -> tuple[Tensor, Tensor]:
        """:meth:`_posterior_moments` of component c in raw units (variance (T, D), pair
        covariances (T, 3)), still in the model frame: independent of the targets, so formed
        once per prepared observation layout and kept with ``cm`` (a new target then costs
        the frame transform of :meth:`_world_variance` only)."""
        def make():
            var, cross = self._posterior_moments(cm, c)
            first, second, _ = self._arm_pairs()
            return var * self.scale ** 2, cross * self.scale[first] * self.scale[second]
        return cm.shared(("frame_moments", c), make)

    def _pair_rotation(self, pose: Tensor) -> tuple[Tensor, Tensor]:
        """cos and sin (n, T, 3) of the rotation F(alpha) -> world of each pair of
        :meth:`_arm_pairs` at every step, for frame poses ``pose`` (n, 3 | 6): the position's
        (x, y) by alpha yaw, the quaternion's (w, z) and (x, y) by half of it. (alpha yaw)
        times the factor 1 or 1/2 is (alpha times the factor) yaw, exactly: a power of two."""
        angle = self._frame_columns()[0].to(pose) * pose[..., None, 2:3]
        return angle.cos(), angle.sin()

    def _frame_columns(self) -> tuple[Tensor, Tensor, Tensor]:
        """alpha times the pair factors of :meth:`_arm_pairs` (T, 3), alpha and 1 - alpha as
        columns (T, 1), formed once per fitted state."""
        def make():
            _, _, factor = self._arm_pairs()
            alpha = self.frame_alpha.to(self.mean)[:, None]
            return alpha * factor, alpha, 1 - alpha
        return self._cached("frame_columns", make)

    def _frame_origin(self, pose: Tensor) -> Tensor:
        """:func:`frames._origin` of frame poses ``pose`` (n, 3 | 6) at every step, (n, T, 3),
        from the cached columns (x, y, yaw * 0 = 0 for the origin's z)."""
        _, alpha, rest = self._frame_columns()
        mask = self._cached("origin_mask", lambda: torch.tensor(
            [1.0, 1.0, 0.0], dtype=self.mean.dtype, device=self.mean.device))
        origin = alpha.to(pose) * (pose[..., None, :3] * mask.to(pose))
        if pose.shape[-1] == 6:
            origin = origin + rest.to(pose) * pose[..., None, 3:6]
        return origin

    def _pair_index(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The channels of :meth:`_arm_pairs` (first, second), the arm's position and the
        quaternion as index tensors (index_select / index_copy_ with these is the cheapest
        way to read and write them), formed once per fitted state."""
        def make():
            first, second, _ = self._arm_pairs()
            pos = self.layout.channels(self.orientation)[:3]
            return tuple(torch.tensor(i, dtype=torch.long, device=self.mean.device)
                         for i in (first, second, pos, self._quat))
        return self._cached("pair_index", make)

    def _world_mean(self, traj: Tensor, pose: Tensor, linear: bool = False,
                    rotation: tuple[Tensor, Tensor] | None = None) -> Tensor:
        """The mean part of :meth:`_to_world`: trajectories (n, T, D) -> raw world units.
        :func:`frames.from_frame` written on the pairs of :meth:`_arm_pairs` (the same
        arithmetic: qz(alpha yaw) * q only mixes (w, z) and (x, y)), with the rotation
        ``rotation`` (:meth:`_pair_rotation`) shared with the variance."""
        first, second, pos, quat = self._pair_index()
        c, s = self._pair_rotation(pose) if rotation is None else rotation
        lin = traj * self.scale + self.offset
        a, b = lin.index_select(-1, first), lin.index_select(-1, second)
        lin.index_copy_(-1, first, c * a - s * b)
        lin.index_copy_(-1, second, s * a + c * b)
        lin.index_add_(-1, pos, self._frame_origin(pose))
        if not linear and self._quat:
            lin.index_copy_(-1, quat, normalize(lin.index_select(-1, quat)))
        return lin

    def _world_variance(self, var: Tensor, cross: Tensor, pose: Tensor,
                        rotation: tuple[Tensor, Tensor] | None = None) -> Tensor:
        """The variance part of :meth:`_to_world`: raw-unit model-frame variances
        (n | 1, T, D) and pair covariances (n | 1, T, 3) -> world variances (n, T, D) for
        frame poses ``pose`` (n, 3 | 6), diag(J Sigma J^T)."""
        first, second, _, _ = self._pair_index()
        c, s = self._pair_rotation(pose) if rotation is None else rotation
        cc, ss = c * c, s * s
        va, vb = var.index_select(-1, first), var.index_select(-1, second)
        mixed = 2 * c * s * cross
        var = var.expand(pose.shape[0], *var.shape[-2:]).clone()
        var.index_copy_(-1, first, (cc * va - mixed + ss * vb).clamp_min(0))
        var.index_copy_(-1, second, (ss * va + mixed + cc * vb).clamp_min(0))
        return var

    def _to_world(self, traj: Tensor, var: Tensor | None, pose: Tensor,
                  cross: Tensor | None = None, linear: bool = False):
        """Normalised model-frame trajectories (n, T, D) (and variances (n | 1, T, D) with the
        covariances ``cross`` (n | 1, T, 3) of the pairs of :meth:`_arm_pairs`) -> raw world
        units for frame poses ``pose`` (n, 3): eq. (13) undone, the arm mapped by
        :func:`frames.from_frame`, its variance diag(J Sigma J^T) with J
        :func:`frames.frame_jacobian` (the frame taken as known; J only mixes those pairs),
        quaternions normalised (not with ``linear``)."""
        out = self._world_mean(traj, pose, linear)
        if var is None:
            return out
        first, second, _ = self._arm_pairs()
        var = self._world_variance(var * self.scale ** 2,
                                   cross * self.scale[first] * self.scale[second], pose)
        return out, var.expand(*out.shape)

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
        w = self._sample_weights(comp, generator)
        if self._framed:      # each draw mapped with its own context (and the mean start)
            return self._to_world(self.mean_trajectory(w), None,
                                  self._with_start(self._frame_pose(self.raw_context(w), comp)))
        return self.to_raw(self.mean_trajectory(w))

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

    def responsibilities(self, demos, context=None) -> Tensor:
        """p(d | whole demonstration) (N, n_components), eq. (8) for new demos (and their
        ``context``, as in :meth:`fit`, for a model with context)."""
        if self.context_spec is None and context is None:
            _, normalised = self.preprocess(demos)
            w = self.weights(normalised.to(self.mean))
        else:
            w = self.extended_weights(demos, context)
        return torch.softmax(self.log_prob_weights(w) + self.log_weights, -1)

    # ------------------------------------------------------------------ conditioning
    def observation(self, observations: Mapping, at=-1, context=None
                    ) -> tuple[cond.ObservationModel | cond.StackedObservation, Tensor, tuple]:
        """The observation model H of eq. (5) for ``observations`` {group: raw values} at steps
        ``at`` (and ``context``; see :meth:`condition` for the shapes), the normalised targets
        y (*b, m) and the batch shape *b."""
        if self._legacy(at, context):
            return self._observation_legacy(observations, at)
        return self._observe(observations, at, context)[:3]

    def _legacy(self, at, context, noise=None) -> bool:
        """One set of steps for every group, no context: the original observation model."""
        if context is not None and self.context_spec is None:
            raise ValueError("context given to a model without context: construct it with "
                             "context={group: size}")
        return self.context_spec is None and not isinstance(at, Mapping) and noise is None

    def _observation_legacy(self, observations: Mapping, at: int | Sequence[int] = -1
                            ) -> tuple[cond.ObservationModel, Tensor, tuple]:
        """The original observation model: one set of steps for all groups, no context."""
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

        def make():
            ch = torch.tensor(channels, device=opts["device"], dtype=torch.long)
            return (cond.ObservationModel(self.basis.to(**opts)[idx], ch,
                                          self.noise_var.to(**opts)[ch], self.num_channels,
                                          torch.tensor(idx, device=opts["device"])),
                    self.offset[ch], self.scale[ch])
        obs, offset, scale = self._layout(("legacy", tuple(observations), tuple(idx)), make)
        y = (y - offset) / scale
        return obs, y.reshape(*batch, -1), batch

    def _observe(self, observations: Mapping, at, context, noise: Mapping | None = None,
                 frame_poses=None):
        """The general observation model (:class:`conditioning.StackedObservation`): every group
        at its own steps, and context. Returns (H, y (*b, m), *b, observed raw frame context
        (*b, 3 M) or None). ``frame_poses``: context that only places the frame of arm
        observations past the start, not observed itself (default: ``context``)."""
        opts = dict(device=self.offset.device, dtype=self.offset.dtype)
        if noise is not None:
            if not isinstance(noise, Mapping):
                raise ValueError(f"noise must be a mapping {{group: variance}}, got {noise!r}")
            unknown = sorted(set(noise) - set(observations))
            if unknown:
                raise ValueError(f"noise names group(s) {unknown} that are not observed; "
                                 f"observed: {list(observations)}")
            for g, v in noise.items():
                if not (_is_real(v) and v > 0):
                    raise ValueError(f"noise for group {g!r} must be a finite number > 0, got "
                                     f"{v!r}")
        if isinstance(at, Mapping):
            unknown = sorted(set(at) - set(observations))
            if unknown:
                raise ValueError(f"at names group(s) {unknown} that are not observed; observed: "
                                 f"{list(observations)}")
            missing = [g for g in observations if g not in at]
            if missing:
                raise ValueError(f"at gives no step for observed group(s) {missing}")
            steps_of = dict(at)
        else:
            steps_of = {g: at for g in observations}
        parsed, batches, ok = [], [], None
        for group, value in observations.items():
            chans = self.layout.channels(group)  # raises on an unknown group
            a = steps_of[group]
            scalar = _is_int(a)
            if not scalar and not isinstance(a, (list, tuple, range)):
                raise TypeError(f"at for group {group!r} must be an int or a list of ints, got "
                                f"{a!r}")
            idx = self._steps([int(a)] if scalar else list(a))
            v = torch.as_tensor(value).to(**opts)
            want = (len(chans),) if scalar else (len(idx), len(chans))
            if tuple(v.shape[-len(want):]) != want or v.ndim > len(want) + 1:
                raise ValueError(f"observation of {group!r} has shape {tuple(v.shape)}; expected "
                                 f"{want} or (B, {', '.join(map(str, want))})")
            finite = torch.isfinite(v).all()
            ok = finite if ok is None else ok & finite
            if scalar:
                v = v.unsqueeze(-2)
            batches.append(tuple(v.shape[:-2]))
            parsed.append((group, chans, idx, v))
        if ok is not None and not bool(ok):             # one check; then name the group
            bad = next(g for g, _, _, v in parsed if not bool(torch.isfinite(v).all()))
            raise ValueError(f"observation of {bad!r} holds NaN or inf")
        ctx = [] if context is None else self.context_spec.observed(context, **opts)
        fctx = ctx if frame_poses is None else self.context_spec.observed(frame_poses, **opts)
        batches += [tuple(v.shape[:-1]) for _, _, v in (ctx if fctx is ctx else ctx + fctx)]
        batch = max(batches, key=len)
        if any(b and b != batch for b in batches):      # each is () or (B,)
            raise ValueError(f"observations disagree in batch shape: {batches}")

        def entries(items):       # context entries: indices (n_x,), raw values (*b, n_x)
            return (torch.tensor([i for _, ii, _ in items for i in ii], device=opts["device"],
                                 dtype=torch.long),
                    torch.cat([v.expand(*batch, v.shape[-1]) for _, _, v in items], -1))
        # what frames need: the frame context and the observed start position (*b, 3)
        # (arm_frame="start_object")
        seen = (*entries(fctx), None) if fctx else None
        if self.arm_frame == "start_object":
            start = next((v[..., idx.index(0), :3] for g, _, idx, v in parsed
                          if g == self.orientation and 0 in idx), None)
            if start is not None:
                start = start.expand(*batch, 3)
                seen = (None, None, start) if seen is None else (seen[0], seen[1], start)
        values = []
        for group, chans, idx, v in parsed:
            if self._quat and group == self.orientation:
                v = self._observed_arm(v, idx, seen)
            _, offset, scale, _ = self._cached(f"group:{group}", lambda g=group: (
                self._group_tensors(g)))
            y = (v - offset) / scale
            values.append(y.expand(*batch, *y.shape[-2:]).reshape(*batch, -1))
        cidx = None
        if ctx:
            cidx, raw = seen[:2] if frame_poses is None else entries(ctx)
            values.append(self.standardise_context_at(raw, cidx))

        def make():
            blocks, steps = [], []
            for group, _, idx, _ in parsed:
                ch, _, _, var = self._cached(f"group:{group}", lambda g=group: (
                    self._group_tensors(g)))
                if noise is not None and group in noise:
                    var = torch.full_like(var, float(noise[group]))
                blocks.append((self.basis.to(**opts)[idx], ch, var))
                steps.append(torch.tensor(idx, device=opts["device"]))
            cnoise = None if cidx is None else self._cached(
                "context_noise", lambda: self.context_spec.noise_vector(**opts) /
                self.ctx_scale ** 2)[cidx]
            return cond.StackedObservation(blocks, self.num_channels, self.num_basis, cidx,
                                           cnoise, self.context_size, steps)
        key = ("stacked", tuple((g, tuple(idx), None if noise is None else noise.get(g))
                                for g, _, idx, _ in parsed),
               None if cidx is None else tuple(cidx.tolist()))
        return self._layout(key, make), torch.cat(values, -1), batch, seen

    def _group_tensors(self, group: str) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """A group's channel indices, offsets, scales and noise variances."""
        ch = torch.tensor(self.layout.channels(group), device=self.offset.device,
                          dtype=torch.long)
        return ch, self.offset[ch], self.scale[ch], self.noise_var.to(self.offset)[ch]

    def _frame_pose_observed(self, seen: tuple | None) -> Tensor:
        """The observed planar pose (*b, 3) of the (single) frame object, for mapping arm
        observations past the start into the model frame."""
        objs = torch.unique(self.frame_object)
        if objs.numel() > 1:
            raise ValueError(f"observing {self.orientation!r} at a step past the start "
                             f"is not supported when components use different frame "
                             f"objects ({objs.long().tolist()}); observe it at step 0")
        j = int(objs[0])
        want = self._frame_idx[3 * j:3 * j + 3]
        have = [] if seen is None or seen[0] is None else seen[0].tolist()
        if not all(i in have for i in want):
            raise ValueError(f"observing {self.orientation!r} at a step past the start "
                             f"(frame blend > 0) in an arm_frame={self.arm_frame!r} model needs "
                             f"the frame object's pose in context "
                             f"(frame_context={self.frame_context!r}) too")
        return seen[1][..., [have.index(i) for i in want]]

    def _prior_quaternions(self) -> Tensor:
        """The prior mixture's mean quaternion (T, 4) at every step, raw units (not unit)."""
        k = self.num_basis
        mean = self.mean[:, :self.num_weights].reshape(self.n_components, self.num_channels, k)
        q = torch.einsum("tk,cqk->ctq", self.basis.to(self.mean), mean[:, self._quat])
        q = (self.mixture_weights[:, None, None] * q).sum(0)
        return q * self.scale[self._quat] + self.offset[self._quat]

    def standardise_context_at(self, raw: Tensor, index: Tensor) -> Tensor:
        """Standardise raw values (..., n) of the context entries ``index`` (n,)."""
        return (raw - self.ctx_offset[index]) / self.ctx_scale[index]

    def _observed_arm(self, v: Tensor, idx: list[int], seen: tuple | None) -> Tensor:
        """Observed arm poses (*b, n_t, 7) (world) -> the model's coordinates: into the blended
        frame (``arm_frame="object"``), quaternion signs in the hemisphere of the prior mixture
        mean at those steps (q and -q are one rotation; the model's quaternions are
        sign-consistent)."""
        chans = self.layout.channels(self.orientation)
        if self.arm_frame == "start_object":        # relative to the start from step 0 on
            alpha = self.frame_alpha.to(v)[idx]
            start = None if seen is None else seen[2]
            if bool((alpha > 0).any()):
                pose = self._frame_pose_observed(seen)
                v = frames.to_frame(v, self._with_start(pose, start)[..., None, :], alpha)
            else:   # F(0) is the start point, unrotated: what to_frame gives, exactly
                start = self._with_start(v.new_zeros(*v.shape[:-2], 3), start)[..., 3:]
                v = v.expand(*start.shape[:-1], *v.shape[-2:])    # a batched start: (B, n_t, 7)
                v = torch.cat([v[..., :3] - start[..., None, :], v[..., 3:]], -1)
        elif self.arm_frame == "object":
            alpha = self.frame_alpha.to(v)[idx]                               # (n_t,)
            if bool((alpha > 0).any()):
                v = frames.to_frame(v, self._frame_pose_observed(seen)[..., None, :], alpha)
        q_mean = self._cached("prior_quaternions", self._prior_quaternions)[idx]  # (n_t, 4)
        q_pos = [chans.index(c) for c in self._quat]
        is_q = self._cached("quaternion_mask", lambda: torch.tensor(
            [float(i in q_pos) for i in range(len(chans))], dtype=v.dtype, device=v.device))
        flip = (v[..., q_pos] * q_mean).sum(-1, keepdim=True) < 0              # (*b, n_t, 1)
        return v * (1 - 2 * (flip * is_q))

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

    def _prior_posterior(self, mixture: bool = False,
                         extrapolation_level: float = 1 - 1e-6) -> TrajectoryPosterior:
        mean, var = self.trajectory_distribution()
        comp = self.log_weights.argmax()
        probs = self.mixture_weights
        post = TrajectoryPosterior(mean[comp], var[comp], comp, probs, torch.zeros_like(probs),
                                   self.mean[comp])
        post._recondition = partial(self._recondition, ({}, {}, None, None), mixture,
                                    extrapolation_level, None, None)
        return post

    def _step_lists(self, observations: Mapping, at) -> tuple[dict, dict]:
        """Observations with every group at a list of steps: ({group: (*b, n_t, c)},
        {group: [steps]})."""
        values, steps = {}, {}
        for group, value in observations.items():
            a = at[group] if isinstance(at, Mapping) and group in at else at
            if isinstance(at, Mapping) and group not in at:
                raise ValueError(f"at gives no step for observed group(s) [{group!r}]")
            v = torch.as_tensor(value)
            if _is_int(a):
                values[group], steps[group] = v.unsqueeze(-2), [int(a)]
            else:
                if not isinstance(a, (list, tuple, range)):
                    raise TypeError(f"at for group {group!r} must be an int or a list of ints, "
                                    f"got {a!r}")
                values[group], steps[group] = v, list(a)
        return values, steps

    def _recondition(self, record: tuple, mixture: bool, extrapolation_level: float,
                     select, component, observations: Mapping, at=-1, context=None, noise=None
                     ) -> TrajectoryPosterior:
        """``post.condition(...)``: the observations of ``record`` (observations, at, context,
        noise) and the new ones, conditioned on at once (the recursive form, exact by
        construction). A group keeps one noise: given again, it must be the same."""
        if not isinstance(observations, Mapping):
            raise TypeError("observations must be a mapping {group: values}")
        old_v, old_s = self._step_lists(record[0], record[1])
        new_v, new_s = self._step_lists(observations, at)
        values, steps = dict(old_v), dict(old_s)
        for group, v in new_v.items():
            if group in values:
                a, b = values[group], v.to(values[group])
                batch = torch.broadcast_shapes(a.shape[:-2], b.shape[:-2])
                values[group] = torch.cat([a.expand(*batch, *a.shape[-2:]),
                                           b.expand(*batch, *b.shape[-2:])], -2)
                steps[group] = steps[group] + new_s[group]
            else:
                values[group], steps[group] = v, new_s[group]
        ctx = record[2]
        if context is not None:
            if self.context_spec is None:
                raise ValueError("context given to a model without context")
            old = {} if ctx is None else {g: v for g, _, v in self.context_spec.observed(ctx)}
            new = {g: v for g, _, v in self.context_spec.observed(context)}
            again = sorted(set(old) & set(new))
            if again:
                raise ValueError(f"context group(s) {again} already observed in this posterior")
            ctx = {**old, **new}
        old_n, new_n = dict(record[3] or {}), dict(noise or {})
        if not isinstance(noise, (Mapping, type(None))):
            raise ValueError(f"noise must be a mapping {{group: variance}}, got {noise!r}")
        stray = sorted(set(new_n) - set(new_v))
        if stray:
            raise ValueError(f"noise names group(s) {stray} that are not observed in this call")
        for g in set(old_v) & set(new_v):
            if old_n.get(g) != new_n.get(g):
                raise ValueError(f"group {g!r} observed before with noise "
                                 f"{old_n.get(g, 'of the model')!r} and now with "
                                 f"{new_n.get(g, 'of the model')!r}: one posterior keeps one "
                                 f"noise per group")
        merged = {**old_n, **new_n}
        return self.condition(values, at=steps, mixture=mixture,
                              extrapolation_level=extrapolation_level, context=ctx,
                              noise=merged or None, select=select, component=component)

    def condition(self, observations: Mapping[str, Tensor], at=-1, mixture: bool = False,
                  extrapolation_level: float = 1 - 1e-6, *, context=None,
                  noise: Mapping[str, float] | None = None,
                  select: Sequence[str] | None = None,
                  component: int | Tensor | None = None) -> TrajectoryPosterior:
        """Condition on desired observations, e.g. ``{"tactile": s_star}`` at the last step.

        ``observations`` maps group names to raw-unit values of shape (c,) or (B, c) for an int
        ``at``, (len(at), c) or (B, len(at), c) for a list. ``at`` is one int or list for every
        group, or a mapping {group: int | list} giving each observed group its own steps.
        ``context`` (models with context): {group: (size,) or (B, size)} for any subset of the
        context groups (or a (c,) / (B, c) tensor of all), raw units, observed with the model's
        ``context_noise``. Unbatched values broadcast against batched ones. ``noise``
        {group: variance} replaces the model's measurement noise of observed groups for this
        call (normalised units, as the constructor's ``noise``), e.g. ``{"arm": 1e-6}`` for a
        robot state measured to 1 mm rather than the demonstrations' noise.

        ``select``: the observed groups (channel or context groups) whose marginal likelihood
        picks the component (eq. 10); default None: everything observed. E.g.
        ``select=["tactile", "object"]`` lets the touch and the object's pose choose the
        interaction while the start state, whose distribution no interaction owns, only shapes
        the posterior. ``component_probs`` are then p(d | selected observations);
        ``log_marginal`` stays that of everything observed.

        ``component``: condition on this component instead of d* (an int for every target, or
        a (*b,) tensor of ints), e.g. the one another model or another call chose;
        ``component_probs`` stay p(d | observations). Not with ``mixture=True``.

        Conditioning happens on the most probable component d* (eq. 10), chosen by the marginal
        likelihood of everything observed, context included; with ``mixture=True`` every
        component is conditioned and the posterior mixture is returned moment-matched (mean and
        variance of the mixture).

        With ``arm_frame="object"`` the posterior is computed in the blended frame and mapped
        to the world with the observed frame context (else the posterior mean of the context):
        the mean exactly, the variance as diag(J Sigma J^T) of the model-frame covariance Sigma
        of each step's arm pose with the frame held fixed (the frame's own measurement
        uncertainty is not propagated). Arm observations are mapped into the blended frame
        with the observed context before conditioning.

        Extrapolation: an observation whose squared Mahalanobis distance under d*'s predictive
        exceeds the ``extrapolation_level`` quantile of the chi-square distribution with m (the
        number of observed values) degrees of freedom is flagged (``posterior.extrapolating``,
        ``posterior.mahalanobis``) and an :class:`ExtrapolationWarning` is issued: the
        posterior then extrapolates the linear-Gaussian model far beyond the demonstrations
        (e.g. arm poses far away) rather than inferring from them.

        Example::

            post = model.condition({"tactile": s_star}, at=-1)          # s_star (15,) or (B, 15)
            post = model.condition({"tactile": S, "hand": H}, at=[150, 199])  # S (2, 15), H (2, 5)
            post = model.condition({"tactile": s_star, "arm": a0, "hand": h0},
                                   at={"tactile": -1, "arm": 0, "hand": 0},
                                   context={"object": pose})     # a context model
            post.mean[..., model.layout.slices["arm"]]     # the inferred arm trajectory (T, 7)
            post.component_probs, post.extrapolating       # p(d | y*) (eq. 10); far from the demos?
        """
        if not (isinstance(extrapolation_level, float) and 0 < extrapolation_level < 1):
            raise ValueError(f"extrapolation_level must be a float in (0, 1), got "
                             f"{extrapolation_level!r}")
        self._require_fitted()
        if not isinstance(observations, Mapping):
            raise TypeError("observations must be a mapping {group: values}")
        legacy = self._legacy(at, context, noise)
        if not observations and context is None:
            if noise:
                raise ValueError(f"noise names group(s) {sorted(noise)} that are not observed")
            return self._prior_posterior(mixture, extrapolation_level)
        seen = None
        if legacy:
            obs, y, batch = self._observation_legacy(observations, at)
        else:
            obs, y, batch, seen = self._observe(observations, at, context, noise)
            if seen is not None:
                flat = lambda x: None if x is None else x.reshape(-1, x.shape[-1])  # noqa: E731
                seen = (seen[0], flat(seen[1]), flat(seen[2]))
        cm = self._conditioning(obs, y.reshape(-1, y.shape[-1]))
        if select is not None:
            self._select_component(cm, select, observations, at, context, noise)
        elif self.independent:
            self._choose_without_independent(cm, observations, at, context, noise)
        if component is not None:
            self._force_component(cm, component, batch, mixture)
        # the mean now; the variance (var_of: a function) when the posterior's is first read
        if self._framed:
            w, traj, var_of = self._condition_object_frame(cm, seen, mixture)
        elif mixture:
            w, traj, var_n = self._moment_matched(cm)
            traj = self.to_raw(traj)
            var_of = lambda: var_n() * self.scale ** 2  # noqa: E731
        else:
            w = cm.weights_mean()
            traj = self.to_raw(self.mean_trajectory(w))
            var_of = partial(self._variance_on_component, cm)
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
        ctx_mean = None if self.context_spec is None else shape(self.raw_context(w))
        return TrajectoryPosterior(shape(traj), lambda: shape(var_of()),
                                   cm.component.reshape(batch),
                                   shape(cm.probs), shape(cm.log_marginal), shape(w),
                                   partial(self._posterior_weight_covariance, cm, batch),
                                   partial(self._posterior_sample, cm, batch, seen),
                                   maha2.sqrt().reshape(batch), extrapolating.reshape(batch),
                                   math.sqrt(limit), ctx_mean,
                                   partial(self._recondition, (observations, at, context, noise),
                                           mixture, extrapolation_level, select, component))

    def _force_component(self, cm: cond.MixtureConditioning, component, batch: tuple,
                         mixture: bool) -> None:
        """Set d* of ``cm`` to ``component`` (an int, or a tensor of the targets' batch shape)."""
        if mixture:
            raise ValueError("component= conditions one component; mixture=True conditions all")
        n = cm.y.shape[0]
        comp = torch.as_tensor(component)
        if comp.is_floating_point() or comp.is_complex() or comp.dtype == torch.bool:
            raise ValueError(f"component must be an int or a tensor of ints, got {component!r}")
        if comp.ndim == 0:
            comp = comp.expand(n)
        elif tuple(comp.shape) != tuple(batch):
            raise ValueError(f"component has shape {tuple(comp.shape)}; the targets' batch "
                             f"shape is {tuple(batch)}")
        comp = comp.reshape(n).to(device=cm.y.device, dtype=torch.long)
        bad = (comp < 0) | (comp >= self.n_components)
        if bool(bad.any()):
            raise ValueError(f"component {int(comp[bad][0])} is not one of the model's "
                             f"{self.n_components} components")
        cm.component = comp

    def _select_component(self, cm: cond.MixtureConditioning, select, observations, at,
                          context, noise) -> None:
        """Set ``cm``'s component probabilities and d* from the observed groups ``select``."""
        if isinstance(select, str) or not isinstance(select, (list, tuple)) or not select:
            raise ValueError(f"select must be a non-empty list of observed group names, got "
                             f"{select!r}")
        ctx_groups = set() if context is None else (
            set(context) if isinstance(context, Mapping) else set(self.context_spec.sizes))
        unknown = sorted(set(select) - set(observations) - ctx_groups)
        if unknown:
            raise ValueError(f"select names group(s) {unknown} that are not observed; observed: "
                             f"{list(observations) + sorted(ctx_groups)}")
        sub_obs = {g: v for g, v in observations.items() if g in select}
        sub_at = {g: (at[g] if isinstance(at, Mapping) else at) for g in sub_obs}
        sub_ctx = None
        if context is not None and ctx_groups & set(select):
            full = context if isinstance(context, Mapping) else {
                g: torch.as_tensor(context)[..., sl] for g, sl in self.context_spec.slices.items()}
            sub_ctx = {g: v for g, v in full.items() if g in select}
        sub_noise = None if noise is None else {g: v for g, v in noise.items() if g in sub_obs}
        self._choose(cm, sub_obs, sub_at, sub_ctx, sub_noise, isinstance(at, Mapping),
                     context)

    def _choose_without_independent(self, cm: cond.MixtureConditioning, observations, at,
                                    context, noise) -> None:
        """Set ``cm``'s component probabilities and d* from the observations but those of
        ``independent`` (context groups; channel groups at the first step). Nothing left: the
        mixture weights choose."""
        values, steps = self._step_lists(observations, at)
        sub_obs, sub_at = {}, {}
        for g, v in values.items():
            keep = list(range(len(steps[g])))
            if g in self.independent:
                keep = [i for i, t in zip(keep, self._steps(steps[g])) if t != 0]
            if keep:
                sub_obs[g] = v[..., keep, :]
                sub_at[g] = [steps[g][i] for i in keep]
        sub_ctx = None
        if context is not None:
            full = context if isinstance(context, Mapping) else {
                g: torch.as_tensor(context)[..., sl] for g, sl in self.context_spec.slices.items()}
            sub_ctx = {g: v for g, v in full.items() if g not in self.independent} or None
        if not sub_obs and sub_ctx is None:
            n = cm.y.shape[0]
            cm.probs = torch.softmax(self.log_weights, -1).expand(n, -1).clone()
            cm.component = cm.probs.argmax(-1)
            return
        sub_noise = None if noise is None else {g: v for g, v in noise.items() if g in sub_obs}
        self._choose(cm, sub_obs, sub_at, sub_ctx, sub_noise, True, context)

    def _choose(self, cm: cond.MixtureConditioning, sub_obs, sub_at, sub_ctx, sub_noise,
                mapped: bool, context=None) -> None:
        """``cm``'s probabilities and d* from the marginal likelihood of a sub-observation;
        ``context`` (all of the call's) still places the frame of arm observations past the
        start where the frame object's pose is not part of the sub-observation."""
        at = sub_at if mapped else next(iter(sub_at.values()), -1)
        if self.context_spec is None and not sub_noise:
            obs, y, _ = self._observation_legacy(sub_obs, at) if not mapped \
                else self._observe(sub_obs, sub_at, None)[:3]
        else:
            frame = context if self._framed and context is not None and \
                self.orientation in sub_obs else None
            obs, y, _, _ = self._observe(sub_obs, sub_at, sub_ctx, sub_noise or None,
                                         frame_poses=frame)
        y = y.reshape(-1, y.shape[-1]).expand(cm.y.shape[0], -1)
        sel = self._conditioning(obs, y)
        cm.probs, cm.component = sel.probs, sel.component

    def _map_pose(self, w: Tensor, comp: Tensor, seen: tuple | None) -> Tensor:
        """Frame pose (n, 3) for mapping a posterior to the world: the observed context
        ``seen`` = (indices, raw values (n, n_x)) where observed, else the posterior mean (the
        context part of the weights w (n, P + c))."""
        raw = self.raw_context(w)
        if seen is not None and seen[0] is not None:
            raw = raw.index_copy(-1, seen[0], seen[1].to(raw))
        return self._with_start(self._frame_pose(raw, comp), None if seen is None else seen[2])

    def _condition_object_frame(self, cm: cond.MixtureConditioning, seen: tuple | None,
                                mixture: bool) -> tuple[Tensor, Tensor, Tensor]:
        """Posterior weights (n, P + c), world mean (n, T, D) and variance (n, T, D) of an
        ``arm_frame="object"`` model (on d*, or moment-matched over components)."""
        n = cm.y.shape[0]
        rows = torch.arange(n, device=cm.y.device)
        if not mixture:
            w = cm.weights_mean()
            pose = self._map_pose(w, cm.component, seen)
            traj = self.mean_trajectory(w)

            def variance() -> Tensor:
                comps = sorted(set(cm.component.tolist()))
                if len(comps) == 1:
                    var, cross = self._frame_moments(cm, comps[0])
                    var, cross = var[None], cross[None]
                else:
                    moments = [self._frame_moments(cm, c) for c in comps]
                    which = torch.searchsorted(torch.tensor(comps, device=cm.y.device),
                                               cm.component)
                    var = torch.stack([v for v, _ in moments])[which]
                    cross = torch.stack([a for _, a in moments])[which]
                return self._world_variance(var, cross, pose, rotation)
            rotation = self._pair_rotation(pose)
            return w, self._world_mean(traj, pose, rotation=rotation), variance
        ws, trajs, poses = [], [], []
        for c in range(self.n_components):
            comp = torch.full((n,), c, device=cm.y.device, dtype=torch.long)
            w_c = cm.posterior_mean(c, rows)
            # the mixture's moments are those of Psi w: quaternions normalised after mixing
            poses.append(self._map_pose(w_c, comp, seen))
            trajs.append(self._to_world(self.mean_trajectory(w_c), None, poses[-1], linear=True))
            ws.append(w_c)
        pw = cm.probs[..., None, None]
        traj_all = torch.stack(trajs, 1)
        traj_lin = (pw * traj_all).sum(1)
        traj = traj_lin.clone()
        traj[..., self._quat] = normalize(traj[..., self._quat])

        def variance() -> Tensor:
            varis = [self._world_variance(*self._frame_moments(cm, c), poses[c])
                     for c in range(self.n_components)]
            var_all = torch.stack(varis, 1)
            return ((pw * (var_all + traj_all ** 2)).sum(1) - traj_lin ** 2).clamp_min(0)
        return (cm.probs[..., None] * torch.stack(ws, 1)).sum(1), traj, variance

    def _posterior_variance(self, cm: cond.MixtureConditioning, c: int) -> Tensor:
        """Per-step variance (T, D) of component c after conditioning: eq. (7) through eq. (3),
        in the span (:meth:`MixtureConditioning.variance_reduction`)."""
        red = cm.variance_reduction(c, self.basis.to(self.mean), self._traj_factor(),
                                    self._traj_columns)
        return (self.prior_var[c] - red).clamp_min(0)

    @property
    def prior_var(self) -> Tensor:
        """Per-step prior variance (n_components, T, D) of every channel, eq. (3) without
        Sigma_y, normalised units (model frame): formed on first use, once per fitted state
        (a fit of a model that is only ever asked for means never pays for it)."""
        self._require_fitted()
        return self._cached("prior_var", lambda: cond.trajectory_prior_variance(
            self.basis.to(self.mean), self.factor[:self.num_weights], self.core, self.sigma2,
            self.num_channels, traj_columns=self._traj_columns()))

    def _traj_factor(self) -> Tensor:
        """Psi U (D, T, r): the span's directions as trajectories, formed once per fitted
        state (what H U and the per-step variances are read from)."""
        return self._cached("traj_factor", lambda: cond.trajectory_factor(
            self.basis.to(self.mean), self.factor[:self.num_weights], self.num_channels))

    def _traj_columns(self) -> Tensor:
        """(Psi U)^T (r, D, T): the same values in the layout of the per-step variances,
        formed once per fitted state when a variance is first asked for."""
        return self._cached("traj_columns",
                            lambda: cond.trajectory_columns_of(self._traj_factor()))

    def _variance_on_component(self, cm: cond.MixtureConditioning) -> Tensor:
        """Raw-unit per-step variance (n, T, D) of every observation's component d*."""
        comps = sorted(set(cm.component.tolist()))
        if len(comps) == 1:
            var = self._posterior_variance(cm, comps[0]).expand(len(cm.y), -1, -1)
        else:
            which = torch.searchsorted(torch.tensor(comps, device=cm.y.device), cm.component)
            var = torch.stack([self._posterior_variance(cm, c) for c in comps])[which]
        return var * self.scale ** 2

    def _moment_matched(self, cm: cond.MixtureConditioning):
        """Mean weights (n, P), mean (n, T, D) and a function giving the variance (n, T, D) of
        the posterior mixture, every component weighted by p(d | y)."""
        rows = torch.arange(cm.y.shape[0], device=cm.y.device)
        ws = [cm.posterior_mean(c, rows) for c in range(self.n_components)]
        w_all = torch.stack(ws, 1)                                             # (n, C, P)
        traj_all = torch.stack([self.mean_trajectory(w) for w in ws], 1)       # (n, C, T, D)
        pw = cm.probs[..., None, None]
        traj = (pw * traj_all).sum(1)

        def variance() -> Tensor:
            var_all = torch.stack([self._posterior_variance(cm, c)
                                   for c in range(self.n_components)])         # (C, T, D)
            return ((pw * (var_all + traj_all ** 2)).sum(1) - traj ** 2).clamp_min(0)
        return (cm.probs[..., None] * w_all).sum(1), traj, variance

    def _posterior_weight_covariance(self, cm: cond.MixtureConditioning, batch: tuple
                                     ) -> Tensor:
        """Dense Sigma_new (*b, P, P) of eq. (7) on every observation's component d*."""
        covs = [cond.posterior_covariance(self.factor, self.core[c], self.sigma2, cm.moments(c))
                for c in cm.component.tolist()]
        return torch.stack(covs).reshape(*batch, *covs[0].shape)

    def _posterior_sample(self, cm: cond.MixtureConditioning, batch: tuple,
                          seen: tuple | None, k: int,
                          generator: torch.Generator | None = None) -> Tensor:
        """k trajectories (k, *b, T, D) from the posterior of every observation's component d*,
        by Matheron's rule: a prior draw moved by the gain times the innovation of a noisy
        draw of the observation is an exact posterior draw. With ``arm_frame="object"`` every
        draw is mapped to the world with the frame the posterior mean uses."""
        if self._framed:
            pose = self._map_pose(cm.weights_mean(), cm.component, seen)      # (n, 3 | 6)
        out = []
        for i, c in enumerate(cm.component.tolist()):
            mom = cm.moments(c)
            w0 = self._sample_weights(torch.full((k,), c, device=cm.y.device), generator)
            eps = torch.randn(k, cm.obs.size, generator=generator, device=w0.device,
                              dtype=w0.dtype) * cm.obs.noise_diag().sqrt()
            shifted = cond.Conditioned(mom.cross, mom.chol, cm.obs.project_mean(w0) + eps)
            draw = self.mean_trajectory(cond.posterior_mean(w0, shifted, cm.y[i]))
            if self._framed:
                draw = self._to_world(draw, None, pose[i].expand(k, pose.shape[-1]))
            out.append(draw)
        draws = torch.stack(out, 1)                                            # (k, n, T, D)
        if self._framed:
            return draws.reshape(k, *batch, *draws.shape[-2:])
        return self.to_raw(draws).reshape(k, *batch, *draws.shape[-2:])

    def forward(self, tactile: Tensor, at: int | Sequence[int] = -1) -> Tensor:
        """Posterior mean trajectory (…, T, D) for desired tactile states: an nn.Module face."""
        return self.condition({"tactile": tactile}, at=at).mean
