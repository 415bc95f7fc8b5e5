#!/usr/bin/env python
"""Side-by-side benchmark of tacpromp_torch against peer ProMP libraries.

Run from the repository root::

    python tests/benchmarks/bench_peers.py                       # paper size, 1 and 2 threads
    python tests/benchmarks/bench_peers.py --n 20 --t 100 --k 20  # quicker
    python tests/benchmarks/bench_peers.py --libs ours --threads 1,2 --repeats 50

All libraries get the same synthetic demonstrations (smooth random trajectories, 27 channels in
the layout tactile 15 / hand 5 / arm 7, fixed seed, float64), the same number of basis functions K,
the same number of steps T and the same ridge coefficient where the library exposes one. For every
operation the script reports the median wall time of several repeats and the ratio peer / ours,
as a markdown table on stdout and as JSON (``--json``).

What is timed for each library (see docs/benchmarks.md for the full description):

* ``fit``: demos (N, T, 27) -> weight mean (27K,) and covariance (27K, 27K).
* ``condition``: observe the 15 tactile channels at the final step (with the per-group noise)
  -> posterior mean and per-step variance of all 27 channels, both (T, 27).
  For the peers this is split into the weight-space update (``condition_w``) and the
  trajectory mean + variance computed by the library (``condition`` is the sum, timed as one call).
* ``sample``: ``--n-samples`` trajectories (n, T, 27) from the fitted primitive.
* ``mixture``: 14-component Gaussian mixture in weight space: ``TacProMPMixture.fit(demos)``
  against ``sklearn.mixture.GaussianMixture(covariance_type="full").fit(W)`` on the flattened
  ridge weights W (N, 27K) of the same demos (sklearn gets the weights for free), at the paper's
  K and at a low K (``--mixture-low-k``) that sklearn handles comfortably.

The peers' fits take minutes at the paper's size; slow operations are repeated only while the
per-operation budget (``--budget``) lasts (at least once), fast ones at least ``--repeats`` times.
"""
from __future__ import annotations

import argparse
import cProfile
import io
import json
import math
import os
import platform
import pstats
import statistics
import sys
import time
import traceback
from importlib import metadata
from pathlib import Path

import numpy as np
import torch

REPO_ROOT = Path(__file__).resolve().parents[2]   # for the git revision in the report

try:
    from threadpoolctl import threadpool_limits
except ImportError:  # pragma: no cover - threadpoolctl comes with scikit-learn
    threadpool_limits = None

LAYOUT = {"tactile": 15, "hand": 5, "arm": 7}
NOISE = {"tactile": 1e-2, "hand": 1e-3, "arm": 1e-4}
N_TACTILE = LAYOUT["tactile"]
N_CHANNELS = sum(LAYOUT.values())
LIBS = ("ours", "movement_primitives", "mp_pytorch", "sklearn")


# --------------------------------------------------------------------------------------------
# data
# --------------------------------------------------------------------------------------------
def make_demos(n: int, t: int, d: int = N_CHANNELS, seed: int = 0, n_latent: int = 6):
    """Smooth random demonstrations (n, t, d), float64, values roughly in [0, 1].

    Every demo is driven by a low-dimensional latent vector, so channels are correlated and
    conditioning on the tactile channels is informative about hand and arm; each channel is a
    mean curve plus latent-weighted smooth (low-frequency sinusoid) modes plus a small
    demo-specific smooth perturbation and 1e-3 white noise; the tactile channels are then
    min-max scaled to [0, 1] over the n demos. Returns (demos, held_out) where
    held_out is one more demo from the same distribution (its final tactile values are the
    conditioning target).
    """
    rng = np.random.default_rng(seed)
    z = np.linspace(0.0, 1.0, t)
    n_freq = 5
    freqs = np.arange(1, n_freq + 1)
    basis = np.concatenate([np.sin(np.pi * freqs[None, :] * z[:, None]),
                            np.cos(np.pi * freqs[None, :] * z[:, None])], axis=1)  # (t, 2F)
    decay = np.concatenate([1.0 / freqs, 1.0 / freqs])
    mean_coef = rng.normal(size=(d, 2 * n_freq)) * decay * 0.3
    mode_coef = rng.normal(size=(n_latent, d, 2 * n_freq)) * decay * 0.1
    offset = rng.uniform(0.3, 0.7, size=d)

    def one(u, eps):
        coef = mean_coef + np.einsum("l,ldf->df", u, mode_coef) + eps
        return offset[None, :] + basis @ coef.T  # (t, d)

    total = n + 1
    u = rng.normal(size=(total, n_latent))
    eps = rng.normal(size=(total, d, 2 * n_freq)) * decay * 0.01
    demos = np.stack([one(u[i], eps[i]) for i in range(total)])
    demos += 1e-3 * rng.normal(size=demos.shape)
    # tactile channels min-max scaled to [0, 1] over the training demos, so that the raw units
    # the peers see equal the normalised units of our model (section II-F): the same tactile
    # noise 1e-2 means the same thing for every library
    tac = slice(0, N_TACTILE)
    lo = demos[:n, :, tac].min(axis=(0, 1))
    hi = demos[:n, :, tac].max(axis=(0, 1))
    demos[:, :, tac] = (demos[:, :, tac] - lo) / (hi - lo)
    return demos[:n].copy(), demos[n].copy()


def ridge_weights(demos: np.ndarray, k: int, ridge: float) -> np.ndarray:
    """Flattened ridge weights (N, D*K), channel-major, of a normalised Gaussian basis."""
    n, t, d = demos.shape
    z = np.linspace(0.0, 1.0, t)
    c = np.linspace(0.0, 1.0, k)
    h = (c[1] - c[0]) if k > 1 else 1.0
    phi = np.exp(-0.5 * ((z[:, None] - c[None, :]) / h) ** 2)
    phi /= phi.sum(axis=1, keepdims=True)
    gram = phi.T @ phi + ridge * np.eye(k)
    rhs = np.einsum("tk,ntd->knd", phi, demos).reshape(k, n * d)
    w = np.linalg.solve(gram, rhs)  # (k, n*d)
    return w.reshape(k, n, d).transpose(1, 2, 0).reshape(n, d * k)


# --------------------------------------------------------------------------------------------
# timing
# --------------------------------------------------------------------------------------------
def time_op(fn, repeats: int, budget: float, warmup: bool):
    """Median wall time of fn().

    Runs fn once; if that took less than `budget`, keeps repeating until `repeats` timed calls
    were made or `budget` seconds are spent (at least 1 timed call). With `warmup` the first call
    is not timed when it is cheap (< 1 s)."""
    times = []
    first_result = None
    start = time.perf_counter()
    t0 = time.perf_counter()
    first_result = fn()
    first = time.perf_counter() - t0
    if not (warmup and first < 1.0):
        times.append(first)
    while len(times) < repeats and (time.perf_counter() - start) + (times[-1] if times else first) <= budget:
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    if not times:
        times.append(first)
    return {"median_s": statistics.median(times), "min_s": min(times), "n": len(times),
            "first_s": first, "times_s": times}, first_result


def set_threads(n: int):
    torch.set_num_threads(n)
    os.environ["OMP_NUM_THREADS"] = str(n)


class _Limits:
    """torch.set_num_threads + threadpoolctl limits for numpy's BLAS."""

    def __init__(self, n):
        self.n = n
        self.ctx = None

    def __enter__(self):
        self.prev = torch.get_num_threads()
        set_threads(self.n)
        if threadpool_limits is not None:
            self.ctx = threadpool_limits(limits=self.n)
            self.ctx.__enter__()
        return self

    def __exit__(self, *exc):
        if self.ctx is not None:
            self.ctx.__exit__(*exc)
        set_threads(self.prev)
        return False


def _chol_jitter(cov: torch.Tensor, rel: float = 1e-10):
    """Cholesky of a (possibly singular) covariance with the smallest jitter (relative to the
    mean diagonal, x10 steps) that succeeds. Returns (L, jitter)."""
    scale = cov.diagonal().mean().clamp_min(1e-300)
    eye = torch.eye(cov.shape[-1], dtype=cov.dtype, device=cov.device)
    jitter = 0.0
    for _ in range(14):
        L, info = torch.linalg.cholesky_ex(cov + jitter * eye)
        if int(info) == 0:
            return L, jitter
        jitter = float(scale) * rel if jitter == 0.0 else jitter * 10.0
    raise RuntimeError("cholesky failed even with jitter %g" % jitter)


# --------------------------------------------------------------------------------------------
# library adapters: fit(demos) ; condition(s_star) -> (mean, var) ; sample(n)
# --------------------------------------------------------------------------------------------
class Ours:
    name = "tacpromp_torch"

    def __init__(self, args):
        from tacpromp_torch import TacProMP  # noqa: F401  (import error reported by caller)
        self.args = args
        self.TacProMP = TacProMP

    def prepare(self, demos_np, s_star_np):
        self.demos = torch.as_tensor(demos_np, dtype=torch.float64)
        self.s_star = torch.as_tensor(s_star_np, dtype=torch.float64)

    def fit(self):
        m = self.TacProMP(layout=LAYOUT, noise=NOISE, num_basis=self.args.k,
                          num_steps=self.args.t, orientation=None)
        m.fit(self.demos)
        self.model = m
        return m

    def condition(self):
        post = self.model.condition({"tactile": self.s_star}, at=-1)
        return post.mean, post.variance

    def condition_batch(self):
        post = self.model.condition({"tactile": self.s_batch}, at=-1)
        return post.mean, post.variance

    def sample(self):
        return self.model.sample(self.args.n_samples)


class MovementPrimitives:
    """movement_primitives.promp.ProMP (numpy).

    fit: ProMP.weights(T, Y, lmbda) per demo (the library's ridge regression; it rebuilds the
    block-diagonal (27K x 27T) basis and pinv's the (27K)^2 Gram for every demo), then
    np.mean / np.cov of the weights and ProMP.from_weight_distribution. (ProMP.imitate, the
    library's EM learner, is far slower: every one of up to 1000 iterations pinv's three
    (27K)^2 matrices per demo; not timed.)
    condition: ProMP.condition_position(y_mean, y_cov, t=1) conditions on *all* 27 dims at t;
    the 12 unobserved channels get variance 1e12 in y_cov (uninformative), the 15 tactile ones
    1e-2. Then mean_trajectory(T) and var_trajectory(T) (the latter forms the full
    (27T x 27T) trajectory covariance and takes its diagonal: the library's only way).
    sample: ProMP.sample_trajectories(T, n, RandomState).
    """
    name = "movement_primitives"

    def __init__(self, args):
        from movement_primitives.promp import ProMP
        self.ProMP = ProMP
        self.args = args

    def prepare(self, demos_np, s_star_np):
        self.demos = demos_np
        self.s_star = s_star_np
        self.times = np.linspace(0.0, 1.0, demos_np.shape[1])

    def fit(self):
        p = self.ProMP(n_dims=N_CHANNELS, n_weights_per_dim=self.args.k)
        # the library normalises T in place: give it a fresh copy every call
        W = np.stack([p.weights(self.times.copy(), y, lmbda=self.args.ridge) for y in self.demos])
        p.from_weight_distribution(W.mean(axis=0), np.cov(W, rowvar=False))
        self.model = p
        return p

    def condition_w(self):
        y_mean = np.zeros(N_CHANNELS)
        y_mean[:N_TACTILE] = self.s_star
        y_var = np.full(N_CHANNELS, 1e12)
        y_var[:N_TACTILE] = NOISE["tactile"]
        return self.model.condition_position(y_mean, np.diag(y_var), t=1.0, t_max=1.0)

    def condition(self):
        post = self.condition_w()
        return post.mean_trajectory(self.times.copy()), post.var_trajectory(self.times.copy())

    def sample(self):
        return self.model.sample_trajectories(self.times.copy(), self.args.n_samples,
                                              np.random.RandomState(0))


class MPPytorch:
    """mp_pytorch ProMP (torch), built by MPFactory.init_mp(mp_type="promp", ...), float64.

    fit: mp.learn_mp_params_from_trajs(times, demos, reg) on the batch of N demos (the
    library's ridge regression; it materialises the (N, 27T, 27K) block-diagonal basis and
    solves N (27K)^2 systems), then torch mean / torch.cov of the weights and the Cholesky
    factor of the covariance (+ minimal jitter; the N=60 sample covariance is singular), which
    the library's probabilistic API (params_L) needs.
    condition: mp_pytorch has no conditioning API. Timed: the basis at the final step from
    mp.basis_gn.basis, the closed-form Gaussian update of the weights on the 15 tactile rows
    (torch.linalg.solve), the Cholesky of the posterior covariance, then the library's
    mp.update_inputs + get_traj_pos (mean) and get_traj_pos_std (variance = std^2; it forms the
    full (27T x 27T) covariance, with its default reg=1e-4 * max diag).
    sample: mp.sample_trajectories(times, params, params_L, num_smp=n).
    """
    name = "mp_pytorch"

    def __init__(self, args):
        from mp_pytorch.mp import MPFactory
        self.MPFactory = MPFactory
        self.args = args

    def _new_mp(self):
        return self.MPFactory.init_mp(
            mp_type="promp",
            mp_args={"num_basis": self.args.k, "basis_bandwidth_factor": 3,
                     "num_basis_outside": 0},
            num_dof=N_CHANNELS, tau=1.0, delay=0.0, dtype=torch.float64, device="cpu")

    def prepare(self, demos_np, s_star_np):
        self.demos = torch.as_tensor(demos_np, dtype=torch.float64)
        self.s_star = torch.as_tensor(s_star_np, dtype=torch.float64)
        n, t, _ = demos_np.shape
        self.times1 = torch.linspace(0.0, 1.0, t, dtype=torch.float64)

    def fit(self):
        mp = self._new_mp()
        n = self.demos.shape[0]
        chunk = self.args.mp_pytorch_chunk or n
        if torch.get_num_threads() > 1 and chunk > 1:
            # torch 2.13.0+cpu (MKL) hangs with "Intel oneMKL ERROR: Parameter 6 was incorrect on
            # entry to DLASWP" in a *batched* float64 LU (torch.linalg.solve) of matrices larger
            # than ~150 when more than one intra-op thread is used; a batch of 1 works.
            chunk = 1
        self.chunk_used = chunk
        ws = []
        for i in range(0, n, chunk):
            d = self.demos[i:i + chunk]
            times = self.times1.expand(d.shape[0], -1)
            ws.append(mp.learn_mp_params_from_trajs(times, d, reg=self.args.ridge)["params"])
        W = torch.cat(ws)
        self.mu = W.mean(0)
        self.cov = torch.cov(W.T)
        self.L, self.jitter = _chol_jitter(self.cov)
        self.mp = mp
        return mp

    def condition_w(self):
        k = self.args.k
        psi = self.mp.basis_gn.basis(self.times1[-1:])[0]  # (K,)
        H = torch.zeros(N_TACTILE, N_CHANNELS * k, dtype=torch.float64)
        for c in range(N_TACTILE):
            H[c, c * k:(c + 1) * k] = psi
        G = self.cov @ H.T  # (27K, 15)
        S = H @ G + NOISE["tactile"] * torch.eye(N_TACTILE, dtype=torch.float64)
        mu = self.mu + G @ torch.linalg.solve(S, self.s_star - H @ self.mu)
        cov = self.cov - G @ torch.linalg.solve(S, G.T)
        cov = 0.5 * (cov + cov.T)
        L, _ = _chol_jitter(cov)
        return mu, L

    def condition(self):
        mu, L = self.condition_w()
        self.mp.update_inputs(times=self.times1, params=mu, params_L=L)
        mean = self.mp.get_traj_pos()
        var = self.mp.get_traj_pos_std() ** 2
        return mean, var

    def sample(self):
        pos, _vel = self.mp.sample_trajectories(times=self.times1, params=self.mu,
                                                params_L=self.L, num_smp=self.args.n_samples)
        return pos


# --------------------------------------------------------------------------------------------
# runs
# --------------------------------------------------------------------------------------------
def _to_np(x):
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def sanity(mean, var, s_star, t):
    mean, var = _to_np(mean), _to_np(var)
    return {"shape_ok": list(mean.shape) == [t, N_CHANNELS] and list(var.shape) == [t, N_CHANNELS],
            "max_abs_final_tactile_minus_target": float(np.abs(mean[-1, :N_TACTILE] - s_star).max()),
            "min_variance": float(var.min()), "finite": bool(np.isfinite(mean).all() and np.isfinite(var).all())}


_POSTERIORS: dict = {}


def run_primitive(lib, args, demos, s_star, threads, results, log, checkpoint=lambda: None):
    name = lib.name
    out = results.setdefault(name, {}).setdefault(str(threads), {})
    lib.prepare(demos, s_star)
    fast = name == "tacpromp_torch"
    reps = args.repeats_ours if fast else args.repeats
    with _Limits(threads):
        log(f"  [{name} | {threads} thr] fit ...")
        r, _ = time_op(lib.fit, reps, args.budget, warmup=fast)
        out["fit"] = r
        if hasattr(lib, "chunk_used"):
            r["demos_per_batch"] = lib.chunk_used
        if hasattr(lib, "jitter"):
            r["cholesky_jitter"] = lib.jitter
        checkpoint()
        log(f"    fit median {r['median_s']:.4g} s (n={r['n']})")
        if hasattr(lib, "condition_w"):
            r, _ = time_op(lib.condition_w, reps, args.budget, warmup=True)
            out["condition_w"] = r
            log(f"    condition_w (weights only) median {r['median_s']:.4g} s (n={r['n']})")
        r, (mean, var) = time_op(lib.condition, reps, args.budget, warmup=True)
        out["condition"] = r
        out["condition_sanity"] = sanity(mean, var, s_star, args.t)
        mean_np, var_np = _to_np(mean), _to_np(var)
        _POSTERIORS[(name, threads)] = (mean_np, var_np)
        ref = _POSTERIORS.get(("tacpromp_torch", threads))
        if ref is not None and name != "tacpromp_torch":
            # same demos, same target, same noise; the bases differ (widths), so expect
            # agreement to a fraction of the demos' spread, not to rounding
            out["condition_vs_ours"] = {
                "rms_mean_diff": float(np.sqrt(((mean_np - ref[0]) ** 2).mean())),
                "max_abs_mean_diff": float(np.abs(mean_np - ref[0]).max()),
                "median_var_ratio": float(np.median(var_np / np.maximum(ref[1], 1e-300))),
                "demo_spread_rms": float(np.sqrt(demos.var(axis=0).mean()))}
        log(f"    condition (+ traj mean/var) median {r['median_s']:.4g} s (n={r['n']}) "
            f"sanity {out['condition_sanity']} vs ours {out.get('condition_vs_ours')}")
        if fast and args.batch:
            lib.s_batch = torch.as_tensor(
                s_star[None, :] + 0.01 * np.random.default_rng(1).normal(size=(args.batch, N_TACTILE)))
            r, (mean, var) = time_op(lib.condition_batch, reps, args.budget, warmup=True)
            out[f"condition_batch{args.batch}"] = r
            log(f"    condition B={args.batch} median {r['median_s']:.4g} s (n={r['n']})")
        r, smp = time_op(lib.sample, reps, args.budget, warmup=True)
        out["sample"] = r
        out["sample_shape"] = list(_to_np(smp).shape)
        log(f"    sample({args.n_samples}) median {r['median_s']:.4g} s (n={r['n']})")
        checkpoint()


def run_mixture(args, demos, threads, results, log, libs, k, tag):
    n = demos.shape[0]
    with _Limits(threads):
        if "ours" in libs:
            out = results.setdefault("tacpromp_torch", {}).setdefault(str(threads), {})
            try:
                from tacpromp_torch import TacProMPMixture
                dt = torch.as_tensor(demos)

                def fit_ours():
                    m = TacProMPMixture(n_components=args.components, layout=LAYOUT, noise=NOISE,
                                        num_basis=k, num_steps=args.t, seed=0, orientation=None)
                    m.fit(dt)
                    return m
                r, _ = time_op(fit_ours, args.repeats_ours, args.budget, warmup=True)
                out[f"mixture_{tag}"] = r
                log(f"  [tacpromp_torch | {threads} thr] mixture K={k} ({N_CHANNELS * k} dims) "
                    f"median {r['median_s']:.4g} s (n={r['n']})")
            except Exception as e:  # noqa: BLE001 - report and go on
                out[f"mixture_{tag}"] = {"error": f"{type(e).__name__}: {e}"}
                log(f"  [tacpromp_torch] mixture {tag} failed: {type(e).__name__}: {e}")
        if "sklearn" in libs:
            from sklearn.mixture import GaussianMixture
            import warnings
            out = results.setdefault("sklearn", {}).setdefault(str(threads), {})
            W = ridge_weights(demos, k, args.ridge)
            info = {}

            def fit_sk():
                with warnings.catch_warnings(record=True) as w:
                    warnings.simplefilter("always")
                    g = GaussianMixture(n_components=args.components, covariance_type="full",
                                        reg_covar=args.reg_covar, max_iter=args.sk_max_iter,
                                        n_init=args.sk_n_init, random_state=0).fit(W)
                info.update(converged=bool(g.converged_), n_iter=int(g.n_iter_),
                            lower_bound=float(g.lower_bound_),
                            warnings=sorted({str(x.message)[:120] for x in w}))
                return g
            try:
                r, _ = time_op(fit_sk, args.repeats, args.budget, warmup=True)
                r.update(info)
                out[f"mixture_{tag}"] = r
                log(f"  [sklearn | {threads} thr] GaussianMixture({args.components}, full) on "
                    f"{W.shape} median {r['median_s']:.4g} s (n={r['n']}) {info}")
            except Exception as e:  # noqa: BLE001
                out[f"mixture_{tag}"] = {"error": f"{type(e).__name__}: {e}", "dims": W.shape[1]}
                log(f"  [sklearn] mixture {tag} on {W.shape} failed: {type(e).__name__}: {e}")


def profile_ours(args, demos, s_star, threads):
    """cProfile of ours fit/condition (printed, top functions by cumulative time)."""
    lib = Ours(args)
    lib.prepare(demos, s_star)
    report = {}
    with _Limits(threads):
        lib.fit()
        lib.condition()
        for op in ("fit", "condition"):
            pr = cProfile.Profile()
            pr.enable()
            for _ in range(3 if op == "fit" else 50):
                getattr(lib, op)()
            pr.disable()
            s = io.StringIO()
            pstats.Stats(pr, stream=s).sort_stats("cumulative").print_stats(25)
            report[op] = s.getvalue()
    return report


# --------------------------------------------------------------------------------------------
# report
# --------------------------------------------------------------------------------------------
def _fmt(sec):
    if sec is None:
        return "-"
    if sec >= 1:
        return f"{sec:.2f} s"
    if sec >= 1e-3:
        return f"{sec * 1e3:.2f} ms"
    return f"{sec * 1e6:.0f} us"


def _get(results, lib, thr, op):
    r = results.get(lib, {}).get(str(thr), {}).get(op)
    if isinstance(r, dict) and "median_s" in r:
        return r["median_s"]
    return None


def _ratio(a, b):
    return f"{a / b:,.0f}x" if (a is not None and b) else "-"


def markdown(results, args, threads_list):
    lines = []
    ops = [("fit", "fit (weights + mean/cov)"),
           ("condition", "condition, 15 tactile @ t=T, -> mean + var (T, 27)"),
           ("condition_w", "  of which weight-space update only (peers)"),
           ("sample", f"sample {args.n_samples} trajectories")]
    if args.batch:
        ops.insert(2, (f"condition_batch{args.batch}", f"condition, batch of B={args.batch} targets"))
    lines.append(f"N={args.n} demos, T={args.t} steps, {N_CHANNELS} channels, K={args.k} "
                 f"basis functions, float64, ridge {args.ridge:g}\n")
    lines.append("| operation | threads | tacpromp_torch | movement_primitives | mp_pytorch | "
                 "movement_primitives / ours | mp_pytorch / ours |")
    lines.append("|---|---|---|---|---|---|---|")
    for op, label in ops:
        for thr in threads_list:
            o = _get(results, "tacpromp_torch", thr, op)
            a = _get(results, "movement_primitives", thr, op)
            b = _get(results, "mp_pytorch", thr, op)
            if o is None and a is None and b is None:
                continue
            ref = o if op != "condition_w" else _get(results, "tacpromp_torch", thr, "condition")
            lines.append(f"| {label} | {thr} | {_fmt(o)} | {_fmt(a)} | {_fmt(b)} | "
                         f"{_ratio(a, ref)} | {_ratio(b, ref)} |")
    lines.append("")
    lines.append(f"Mixture, {args.components} components, full covariances in weight space:\n")
    lines.append("| data | threads | TacProMPMixture.fit(demos) | sklearn GaussianMixture.fit(W) | "
                 "sklearn / ours | sklearn notes |")
    lines.append("|---|---|---|---|---|---|")
    for tag, k in (("paper", args.k), ("low", args.mixture_low_k)):
        for thr in threads_list:
            o = _get(results, "tacpromp_torch", thr, f"mixture_{tag}")
            s = _get(results, "sklearn", thr, f"mixture_{tag}")
            sr = results.get("sklearn", {}).get(str(thr), {}).get(f"mixture_{tag}", {})
            orr = results.get("tacpromp_torch", {}).get(str(thr), {}).get(f"mixture_{tag}", {})
            if o is None and s is None and not sr and not orr:
                continue
            note = sr.get("error") or (f"converged={sr.get('converged')}, n_iter={sr.get('n_iter')}"
                                       if sr else "-")
            if orr.get("error"):
                note += f"; ours: {orr['error']}"
            lines.append(f"| N={args.n}, K={k} ({N_CHANNELS * k} dims) | {thr} | {_fmt(o)} | "
                         f"{_fmt(s)} | {_ratio(s, o)} | {note} |")
    return "\n".join(lines)


def machine_info():
    cpu = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    vers = {}
    for p in ("torch", "numpy", "scipy", "scikit-learn", "movement_primitives", "mp_pytorch",
              "tacpromp-torch"):
        try:
            vers[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            vers[p] = None
    git = None
    try:
        import subprocess
        head = subprocess.run(["git", "-C", str(REPO_ROOT), "rev-parse", "--short", "HEAD"],
                              capture_output=True, text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(REPO_ROOT), "status", "--porcelain",
                                "tacpromp_torch"], capture_output=True, text=True,
                               timeout=10).stdout.strip()
        git = {"head": head, "tacpromp_torch_uncommitted_changes": bool(dirty)}
    except Exception:  # noqa: BLE001
        pass
    return {"cpu": cpu, "logical_cpus": os.cpu_count(), "git": git, "python": platform.python_version(),
            "platform": platform.platform(), "versions": vers,
            "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=60, help="number of demos (default 60)")
    ap.add_argument("--t", type=int, default=200, help="steps per demo (default 200)")
    ap.add_argument("--k", type=int, default=50, help="basis functions per channel (default 50)")
    ap.add_argument("--repeats", type=int, default=5,
                    help="timed repeats for the peers (bounded by --budget; default 5)")
    ap.add_argument("--repeats-ours", type=int, default=30,
                    help="timed repeats for tacpromp_torch (default 30)")
    ap.add_argument("--budget", type=float, default=20.0,
                    help="seconds per operation after which no more repeats start (default 20)")
    ap.add_argument("--threads", default="1,2", help="comma list of thread counts (default 1,2)")
    ap.add_argument("--libs", default=",".join(LIBS), help=f"comma list from {LIBS}")
    ap.add_argument("--ridge", type=float, default=1e-6,
                    help="ridge coefficient of the peers' least squares (default 1e-6, as ours)")
    ap.add_argument("--n-samples", type=int, default=100, help="trajectories to sample (default 100)")
    ap.add_argument("--batch", type=int, default=1000,
                    help="also time ours conditioning a batch of B targets (0: skip; default 1000)")
    ap.add_argument("--components", type=int, default=14, help="mixture components (default 14)")
    ap.add_argument("--reg-covar", type=float, default=1e-6,
                    help="sklearn reg_covar (default 1e-6, as TacProMPMixture's reg)")
    ap.add_argument("--sk-max-iter", type=int, default=200,
                    help="sklearn max_iter (default 200, as TacProMPMixture's max_iter)")
    ap.add_argument("--sk-n-init", type=int, default=5,
                    help="sklearn n_init (default 5, as TacProMPMixture's n_init restarts)")
    ap.add_argument("--mixture-low-k", type=int, default=5,
                    help="K of the low-dimensional mixture comparison (default 5 -> 135 dims)")
    ap.add_argument("--no-mixture", action="store_true", help="skip the mixture comparison")
    ap.add_argument("--mp-pytorch-chunk", type=int, default=0,
                    help="fit mp_pytorch on chunks of this many demos (0: one batch; default 0)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--profile", action="store_true", help="cProfile ours fit/condition")
    ap.add_argument("--json", default="tests/benchmarks/results/bench_peers.json",
                    help="where to write the JSON results")
    ap.add_argument("--child-timeout", type=float, default=3600.0,
                    help="seconds after which one thread setting's run is killed (default 3600)")
    ap.add_argument("--in-process", action="store_true",
                    help="run all thread settings in this process (default: one child each)")
    ap.add_argument("--_child-out", dest="child_out", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--from-json", default=None,
                    help="only print the tables of an earlier run's JSON (no timing)")
    args = ap.parse_args(argv)
    if args.from_json:
        results = json.loads(Path(args.from_json).read_text())
        old = argparse.Namespace(**results["args"])
        thr = [int(x) for x in old.threads.split(",") if x]
        print(markdown(results, old, thr))
        print(f"\nmachine: {results['machine']}\nchildren: {results.get('children')}")
        return results

    threads_list = [int(x) for x in args.threads.split(",") if x]
    libs = [x.strip() for x in args.libs.split(",") if x.strip()]
    for x in libs:
        if x not in LIBS:
            ap.error(f"unknown library {x!r}; choose from {LIBS}")

    if args.child_out is None and not args.in_process:
        return parent(args, argv if argv is not None else sys.argv[1:], threads_list, libs)
    return child(args, threads_list, libs)


def _loadavg():
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def log(msg):
    print(msg, file=sys.stderr, flush=True)


def parent(args, argv, threads_list, libs):
    """One child process per thread setting (threads fixed from process start through
    OMP/MKL/OPENBLAS_NUM_THREADS; a hang in one setting cannot take the others down)."""
    import subprocess
    import tempfile
    results = {"machine": machine_info(), "args": vars(args), "status": {}, "children": {}}
    log(f"machine: {results['machine']['cpu']} x{results['machine']['logical_cpus']}")
    for thr in threads_list:
        with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
            out = f.name
        child_argv = [a for a in argv]
        cmd = [sys.executable, os.path.abspath(__file__), *child_argv, "--threads", str(thr),
               "--_child-out", out]
        env = dict(os.environ, OMP_NUM_THREADS=str(thr), MKL_NUM_THREADS=str(thr),
                   OPENBLAS_NUM_THREADS=str(thr))
        load0 = _loadavg()
        log(f"== threads = {thr} (child process); load average {load0}")
        t0 = time.perf_counter()
        try:
            rc = subprocess.run(cmd, env=env, timeout=args.child_timeout).returncode
        except subprocess.TimeoutExpired:
            rc = "timeout"
        results["children"][str(thr)] = {"rc": rc, "wall_s": time.perf_counter() - t0,
                                         "loadavg_before": load0, "loadavg_after": _loadavg()}
        try:
            sub = json.loads(Path(out).read_text())
        except (OSError, ValueError):
            sub = {}
        finally:
            try:
                os.unlink(out)
            except OSError:
                pass
        for key, val in sub.items():
            if key in ("machine", "args"):
                continue
            if key == "status":
                results["status"].update(val)
            elif key == "profile_ours":
                results["profile_ours"] = val
            elif isinstance(val, dict):
                results.setdefault(key, {}).update(val)
        if rc != 0:
            log(f"!! child for threads={thr} ended with {rc}; partial results kept")
    return finish(args, results, threads_list)


def child(args, threads_list, libs):
    torch.set_default_dtype(torch.float64)
    demos, held_out = make_demos(args.n, args.t, seed=args.seed)
    s_star = held_out[-1, :N_TACTILE].copy()
    results = {"machine": machine_info(), "args": vars(args), "status": {}}

    def checkpoint():
        if args.child_out:
            Path(args.child_out).write_text(json.dumps(results, default=str))

    adapters = []
    for name, cls in (("ours", Ours), ("movement_primitives", MovementPrimitives),
                      ("mp_pytorch", MPPytorch)):
        if name not in libs:
            continue
        try:
            adapters.append(cls(args))
            results["status"][name] = "ok"
            if name == "ours":
                import tacpromp_torch
                results["status"]["ours_path"] = tacpromp_torch.__file__
        except Exception as e:  # noqa: BLE001
            msg = f"{type(e).__name__}: {e}"
            results["status"][name] = f"unavailable ({msg})"
            if name == "ours":
                log("!! tacpromp_torch core is not importable yet (" + msg + "): our side is "
                    "skipped and no ratios can be computed; the peers are still timed.")
            else:
                log(f"!! {name} unavailable: {msg}")
    if "ours" in libs and results["status"].get("ours") != "ok":
        libs = [x for x in libs if x != "ours"]
    if "sklearn" in libs:
        try:
            import sklearn  # noqa: F401
            results["status"]["sklearn"] = "ok"
        except ImportError as e:
            results["status"]["sklearn"] = f"unavailable ({e})"
            libs.remove("sklearn")

    for thr in threads_list:
        log(f"== threads = {thr}")
        for lib in adapters:
            try:
                run_primitive(lib, args, demos, s_star, thr, results, log, checkpoint)
            except Exception as e:  # noqa: BLE001
                results.setdefault(lib.name, {}).setdefault(str(thr), {})["error"] = \
                    f"{type(e).__name__}: {e}"
                log(f"!! {lib.name} failed: {traceback.format_exc()}")
            checkpoint()
        if not args.no_mixture:
            run_mixture(args, demos, thr, results, log, libs, args.k, "paper")
            checkpoint()
            run_mixture(args, demos, thr, results, log, libs, args.mixture_low_k, "low")
            checkpoint()

    if args.profile and "ours" in libs:
        results["profile_ours"] = profile_ours(args, demos, s_star, threads_list[0])
        for op, txt in results["profile_ours"].items():
            log(f"---- cProfile ours {op} (threads={threads_list[0]}) ----\n{txt}")
        checkpoint()
    if args.child_out:
        checkpoint()
        return results
    return finish(args, results, threads_list)


def finish(args, results, threads_list):
    best = {}
    for op in ("fit", "condition", "sample", "mixture_paper"):
        cand = {thr: _get(results, "tacpromp_torch", thr, op) for thr in threads_list}
        cand = {k: v for k, v in cand.items() if v is not None}
        if cand:
            best[op] = min(cand, key=cand.get)
    if best:
        results["ours_fastest_threads"] = best
    table = markdown(results, args, threads_list)
    results["markdown"] = table
    print(table)
    if best:
        print(f"\nfastest thread setting for tacpromp_torch per op: {best}")
    if args.json:
        p = Path(args.json)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(results, indent=1, default=str))
        log(f"wrote {p}")
    return results


if __name__ == "__main__":
    main()
