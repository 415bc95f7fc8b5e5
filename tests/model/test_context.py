"""Context in the model and heterogeneous observations, against dense Gaussian conditioning on
the full joint covariance of weights and context (explicit H, explicit noise, numpy/scipy)."""
from __future__ import annotations

import copy
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
import torch

from tacpromp_torch import TacProMP, TacProMPMixture
from tacpromp_torch.checkpoint import load_checkpoint, save_model
from tacpromp_torch.conditioning import ObservationModel, StackedObservation

from small_data import SMALL, SMALL_NOISE, _small_demos

CTX_NOISE = {"object": [1e-6, 4e-6, 1e-4]}


def _context_demos(n=24, seed=0):
    """Small demos whose arm position and tactile response depend on a 3-value context."""
    g = torch.Generator().manual_seed(seed + 1)
    demos = _small_demos(n=n, seed=seed).clone()
    ctx = torch.randn(n, 3, generator=g, dtype=torch.float64) * torch.tensor([0.05, 0.03, 0.3])
    ramp = torch.linspace(0, 1, demos.shape[1], dtype=torch.float64)[:, None]
    demos[:, :, 5:7] += ramp * ctx[:, None, :2]                       # arm x, y follow the object
    demos[:, :, 0] += 2000 * ramp[:, 0] * ctx[:, None, 2]              # a tactile channel the yaw
    return demos, ctx


def _model(cls=TacProMPMixture, n_components=2, **kw):
    args = dict(num_basis=8, num_steps=40, context={"object": 3}, context_noise=CTX_NOISE, seed=0)
    args.update(kw)
    if cls is TacProMP:
        return TacProMP(SMALL, SMALL_NOISE, **args)
    return cls(n_components, SMALL, SMALL_NOISE, **args)


@pytest.fixture(scope="module")
def fitted():
    demos, ctx = _context_demos()
    return _model().fit(demos, context={"object": ctx}), demos, ctx


def _dense(model, comp):
    u, core = model.factor.numpy(), model.core[comp].numpy()
    p = u.shape[0]
    return model.mean[comp].numpy(), u @ core @ u.T + float(model.sigma2) * (np.eye(p) - u @ u.T)


def _explicit_h(model, items, ctx_index):
    """Dense H (m, P + c) and noise (m,): items [(group, steps)], rows t-major per group."""
    phi = model.basis.numpy()
    k, p, c = model.num_basis, model.num_weights, model.context_size
    rows, noise = [], []
    for group, steps in items:
        chans = model.layout.channels(group)
        for t in steps:
            for ch in chans:
                h = np.zeros(p + c)
                h[ch * k:(ch + 1) * k] = phi[t]
                rows.append(h)
                noise.append(model.layout.noise[group])
    scale = model.ctx_scale.numpy()
    raw_noise = np.concatenate([CTX_NOISE["object"]])
    for j in ctx_index:
        h = np.zeros(p + c)
        h[p + j] = 1.0
        rows.append(h)
        noise.append(raw_noise[j] / scale[j] ** 2)
    return np.array(rows), np.array(noise)


def _normalised_targets(model, items, values, ctx_index, ctx_values):
    off, sc = model.offset.numpy(), model.scale.numpy()
    y = []
    for (group, _), v in zip(items, values):
        chans = model.layout.channels(group)
        y.append(((v.numpy() - off[chans]) / sc[chans]).reshape(-1))
    if ctx_index:
        y.append((ctx_values.numpy() - model.ctx_offset.numpy()[ctx_index]) /
                 model.ctx_scale.numpy()[ctx_index])
    return np.concatenate(y)


def _dense_posterior(model, h, noise, y):
    """Per component: log marginal, posterior mean and covariance (numpy, scipy solves)."""
    out = []
    for comp in range(model.n_components):
        mu, cov = _dense(model, comp)
        s = h @ cov @ h.T + np.diag(noise)
        gain = scipy.linalg.solve(s, h @ cov, assume_a="pos").T
        innov = y - h @ mu
        _, logdet = np.linalg.slogdet(s)
        ll = -0.5 * (innov @ np.linalg.solve(s, innov) + logdet + len(y) * np.log(2 * np.pi))
        out.append((ll, mu + gain @ innov, cov - gain @ h @ cov))
    return out


def test_heterogeneous_context_conditioning_matches_dense_reference(fitted, block_basis):
    model, demos, ctx = fitted
    raw, _ = model.preprocess(demos[:1])
    items = [("tactile", [39, 20]), ("hand", [5]), ("arm", [0, 3])]
    values = [raw[0, [39, 20], :3] + 40.0, raw[0, [5], 3:5], raw[0, [0, 3], 5:]]
    pose = ctx[0] + torch.tensor([0.01, -0.01, 0.05], dtype=torch.float64)
    obs = {"tactile": values[0], "hand": values[1][0], "arm": values[2]}
    post = model.condition(obs, at={"tactile": [39, 20], "hand": 5, "arm": [0, 3]},
                           context={"object": pose})
    h, noise = _explicit_h(model, items, [0, 1, 2])
    y = _normalised_targets(model, items, values, [0, 1, 2], pose)
    ref = _dense_posterior(model, h, noise, y)
    ll = np.array([r[0] for r in ref])
    np.testing.assert_allclose(post.log_marginal.numpy(), ll, atol=1e-8, rtol=1e-10)
    logits = ll + model.log_weights.numpy()
    probs = np.exp(logits - scipy.special.logsumexp(logits))
    np.testing.assert_allclose(post.component_probs.numpy(), probs, atol=1e-10)
    d = int(np.argmax(probs))
    assert int(post.component) == d
    _, mu, cov = ref[d]
    np.testing.assert_allclose(post.weights_mean.numpy(), mu, atol=1e-8)
    np.testing.assert_allclose(post.weight_covariance().numpy(), cov, atol=1e-8)
    np.testing.assert_allclose(post.context_mean.numpy(),
                               mu[-3:] * model.ctx_scale.numpy() + model.ctx_offset.numpy(),
                               atol=1e-10)
    # the trajectory: Psi w (normalised) and diag(Psi Sigma Psi^T)
    psi = block_basis(model)
    p = model.num_weights
    t, dd = model.num_steps, model.num_channels
    mean_ref = (psi @ mu[:p]).reshape(t, dd)
    var_ref = np.einsum("ij,jk,ik->i", psi, cov[:p, :p], psi).reshape(t, dd)
    sc, off = model.scale.numpy(), model.offset.numpy()
    mean = (post.mean.numpy() - off) / sc
    np.testing.assert_allclose(mean[:, :8], mean_ref[:, :8], atol=1e-8)
    q = mean_ref[:, 8:]
    np.testing.assert_allclose(mean[:, 8:], q / np.linalg.norm(q, axis=1, keepdims=True),
                               atol=1e-8)
    np.testing.assert_allclose(post.variance.numpy() / sc ** 2, var_ref, atol=1e-9)


def test_context_only_and_partial_context_match_dense_reference(fitted):
    model, _, ctx = fitted
    pose = ctx[3, :2] + 0.02                                     # x, y only: a partial group
    # partial context is a whole group in this API: observe the full group with a tensor
    post = model.condition({}, context=torch.cat([pose, ctx[3, 2:]]))
    h, noise = _explicit_h(model, [], [0, 1, 2])
    y = _normalised_targets(model, [], [], [0, 1, 2], torch.cat([pose, ctx[3, 2:]]))
    ref = _dense_posterior(model, h, noise, y)
    d = int(post.component)
    np.testing.assert_allclose(post.weights_mean.numpy(), ref[d][1], atol=1e-8)
    np.testing.assert_allclose(post.log_marginal.numpy(), [r[0] for r in ref], atol=1e-8)


def test_context_covariance_is_the_demos_covariance_not_sigma2():
    """With N << P the context axes are in the span: a single primitive's context covariance
    is the sample covariance of the standardised context (+ reg), and its cross covariance with
    the weights that of the demos; the context is not squeezed into sigma2."""
    demos, ctx = _context_demos(n=10)
    model = _model(TacProMP).fit(demos, context={"object": ctx})
    assert model.num_weights + 3 > 10            # far fewer demos than dimensions
    _, cov = _dense(model, 0)
    x = ((ctx - model.ctx_offset) / model.ctx_scale).numpy()
    ref = np.cov(x.T, bias=True) + model.reg * np.eye(3)
    np.testing.assert_allclose(cov[-3:, -3:], ref, atol=1e-10)
    _, normalised = model.preprocess(demos)
    w = model.weights(normalised).numpy()
    cross = ((w - w.mean(0)).T @ (x - x.mean(0))) / len(x)
    np.testing.assert_allclose(cov[:-3, -3:], cross, atol=1e-10)


def test_batched_equals_loop_and_unbatched_broadcasts(fitted):
    model, demos, ctx = fitted
    raw, _ = model.preprocess(demos[:3])
    s, a0 = raw[:, -1, :3], raw[:, 0, 5:]
    at = {"tactile": -1, "arm": 0}
    post = model.condition({"tactile": s, "arm": a0}, at=at, context={"object": ctx[:3]})
    for i in range(3):
        one = model.condition({"tactile": s[i], "arm": a0[i]}, at=at,
                              context={"object": ctx[i]})
        torch.testing.assert_close(post.mean[i], one.mean, atol=1e-12, rtol=1e-12)
        torch.testing.assert_close(post.variance[i], one.variance, atol=1e-12, rtol=1e-12)
        torch.testing.assert_close(post.component_probs[i], one.component_probs, atol=1e-12,
                                   rtol=1e-12)
    # one start state for three targets broadcasts
    shared = model.condition({"tactile": s, "arm": a0[0]}, at=at, context={"object": ctx[:3]})
    for i in range(3):
        one = model.condition({"tactile": s[i], "arm": a0[0]}, at=at, context={"object": ctx[i]})
        torch.testing.assert_close(shared.mean[i], one.mean, atol=1e-12, rtol=1e-12)


def test_dict_at_equals_legacy_at_without_context(fitted_small):
    model, demos = fitted_small
    raw, _ = model.preprocess(demos[:2])
    legacy = model.condition({"tactile": raw[:, [5, 39], :3], "hand": raw[:, [5, 39], 3:5]},
                             at=[5, 39])
    new = model.condition({"tactile": raw[:, [5, 39], :3], "hand": raw[:, [5, 39], 3:5]},
                          at={"tactile": [5, 39], "hand": [5, 39]})
    torch.testing.assert_close(new.mean, legacy.mean, atol=1e-12, rtol=1e-12)
    torch.testing.assert_close(new.variance, legacy.variance, atol=1e-12, rtol=1e-12)
    torch.testing.assert_close(new.log_marginal, legacy.log_marginal, atol=1e-10, rtol=1e-12)


def test_stacked_observation_equals_the_single_group_operator(fitted_small):
    model, _ = fitted_small
    basis, noise = model.basis[[3, 39]], model.noise_var[[0, 1, 2]]
    ch = torch.tensor([0, 1, 2])
    old = ObservationModel(basis, ch, noise, model.num_channels)
    new = StackedObservation([(basis, ch, noise)], model.num_channels, model.num_basis)
    torch.testing.assert_close(new.project_factor(model.factor), old.project_factor(model.factor))
    torch.testing.assert_close(new.project_mean(model.mean), old.project_mean(model.mean))
    torch.testing.assert_close(new.gram(), old.gram())
    torch.testing.assert_close(new.transpose_dense(), old.transpose_dense())
    torch.testing.assert_close(new.noise_diag(), old.noise_diag())


def test_gradients_reach_targets_and_context(fitted):
    model, demos, ctx = fitted
    raw, _ = model.preprocess(demos[:2])
    s = raw[:, -1, :3].clone().requires_grad_(True)
    pose = ctx[:2].clone().requires_grad_(True)
    a0 = raw[:, 0, 5:8].clone()

    def f(s, pose):
        arm0 = torch.cat([a0, raw[:, 0, 8:]], -1)
        post = model.condition({"tactile": s, "arm": arm0}, at={"tactile": -1, "arm": 0},
                               context={"object": pose})
        return post.mean[:, ::9, :8], post.context_mean

    assert torch.autograd.gradcheck(f, (s, pose), eps=1e-6, atol=1e-5)


def test_float32_close_to_float64():
    demos, ctx = _context_demos()
    m64 = _model().fit(demos, context={"object": ctx})
    m32 = _model().fit(demos.float(), context={"object": ctx.float()})
    assert m32.mean.dtype == torch.float32
    raw, _ = m64.preprocess(demos[:2])
    obs = {"tactile": raw[:, -1, :3], "arm": raw[:, 0, 5:]}
    at = {"tactile": -1, "arm": 0}
    p64 = m64.condition(obs, at=at, context={"object": ctx[:2]})
    p32 = m32.condition({k: v.float() for k, v in obs.items()}, at=at,
                        context={"object": ctx[:2].float()})
    assert p32.mean.dtype == torch.float32
    assert torch.equal(p32.component, p64.component)
    scale = raw.abs().amax((0, 1)) + 1.0
    assert float(((p32.mean.double() - p64.mean) / scale).abs().max()) < 1e-3


def test_context_changes_the_fit_only_by_extending_it(fitted):
    """The weight part of a context model's span is the no-context model's span."""
    model, demos, ctx = fitted
    plain = TacProMPMixture(2, SMALL, SMALL_NOISE, num_basis=8, num_steps=40, seed=0)
    data_plain = plain.prepare_fit(demos)
    data_ctx = _model().prepare_fit(demos, context={"object": ctx})
    p, r = data_plain.span.factor.shape
    assert torch.equal(data_ctx.span.factor[:p, :r], data_plain.span.factor)
    assert torch.equal(data_ctx.span.factor[p:, r:], torch.eye(3, dtype=torch.float64))
    assert float(data_ctx.span.factor[:p, r:].abs().max()) == 0
    assert data_ctx.span.const == data_plain.span.const


def test_responsibilities_use_the_context(fitted):
    model, demos, ctx = fitted
    resp = model.responsibilities(demos[:4], context={"object": ctx[:4]})
    w = model.extended_weights(demos[:4], {"object": ctx[:4]})
    mu = [_dense(model, c) for c in range(model.n_components)]
    from scipy.stats import multivariate_normal
    ll = np.stack([multivariate_normal(m, c, allow_singular=False).logpdf(w.numpy())
                   for m, c in mu], -1) + model.log_weights.numpy()
    ref = np.exp(ll - scipy.special.logsumexp(ll, axis=-1, keepdims=True))
    np.testing.assert_allclose(resp.numpy(), ref, atol=1e-8)


@pytest.mark.parametrize("call, match", [
    (lambda m, c: m.condition({}, context={"table": c[0]}), "unknown context group"),
    (lambda m, c: m.condition({}, context={"object": c[0, :2]}), "shape"),
    (lambda m, c: m.condition({}, context={"object": c[0] * float("nan")}), "NaN"),
    (lambda m, c: m.condition({}, context=torch.zeros(4)), "shape"),
    (lambda m, c: m.condition({"tactile": torch.zeros(3)}, at={"tactile": -1, "hand": 0}),
     "not observed"),
    (lambda m, c: m.condition({"tactile": torch.zeros(3), "hand": torch.zeros(2)},
                              at={"tactile": -1}), "no step"),
    (lambda m, c: m.condition({"tactile": torch.zeros(2, 3), "hand": torch.zeros(2, 2)},
                              at={"tactile": -1, "hand": [0, 1]}, context={"object": c[:3]}),
     "batch shape"),
    (lambda m, c: m.condition({"tactile": torch.zeros(2, 2, 3)}, at={"tactile": -1}), "shape"),
    (lambda m, c: m.responsibilities(torch.zeros(1, 40, 12))[0], "context"),
])
def test_bad_context_inputs_raise(fitted, call, match):
    model, _, ctx = fitted
    with pytest.raises(ValueError, match=match):
        call(model, ctx)


def test_bad_step_types_raise_type_errors(fitted):
    model, _, _ = fitted
    for at in ({"tactile": 1.5}, {"tactile": "last"}, {"tactile": [True]}):
        with pytest.raises(TypeError, match="int"):
            model.condition({"tactile": torch.zeros(3)}, at=at)


def test_bad_fit_context_and_options_raise(fitted_small):
    demos, ctx = _context_demos(n=6)
    with pytest.raises(ValueError, match="pass the demos' context"):
        _model().fit(demos)
    with pytest.raises(ValueError, match="missing"):
        _model(context={"object": 3, "table": 2}).fit(demos, context={"object": ctx})
    with pytest.raises(ValueError, match="unknown context group"):
        _model().fit(demos, context={"object": ctx, "table": ctx})
    with pytest.raises(ValueError, match="shape"):
        _model().fit(demos, context={"object": ctx[:5]})
    with pytest.raises(ValueError, match="NaN"):
        _model().fit(demos, context={"object": ctx * float("nan")})
    with pytest.raises(ValueError, match="without context"):
        TacProMP(SMALL, SMALL_NOISE, num_basis=8, num_steps=40).fit(demos,
                                                                     context={"object": ctx})
    model, _ = fitted_small
    with pytest.raises(ValueError, match="without context"):
        model.condition({"tactile": torch.zeros(3)}, context={"object": ctx[0]})
    with pytest.raises(ValueError, match="context_noise"):
        TacProMP(SMALL, SMALL_NOISE, context_noise={"object": 1e-6})
    with pytest.raises(ValueError, match="context_noise"):
        _model(context_noise={"object": [1e-6, 1e-6]})
    with pytest.raises(ValueError, match="context_noise"):
        _model(context_noise={"object": -1.0})
    with pytest.raises(ValueError, match="positive int"):
        _model(context={"object": 0})
    with pytest.raises(ValueError, match="arm_frame"):
        _model(arm_frame="table")
    with pytest.raises(ValueError, match="needs a context"):
        TacProMP(SMALL, SMALL_NOISE, arm_frame="object")
    with pytest.raises(ValueError, match="3 values per object"):
        _model(context={"object": 4}, context_noise=None, arm_frame="object")
    with pytest.raises(ValueError, match="name the one"):
        _model(context={"a": 3, "b": 3}, context_noise=None, arm_frame="object")
    with pytest.raises(ValueError, match="only with"):
        _model(frame_context="object")
    with pytest.raises(ValueError, match="frame_ramp"):
        _model(arm_frame="object", frame_ramp=(0.5, 0.2))


@pytest.mark.parametrize("frame", ["world", "object", "start_object"])
def test_checkpoint_round_trip_of_a_context_model(tmp_path, frame):
    demos, ctx = _context_demos()
    model = _model(arm_frame=frame).fit(demos, context={"object": ctx})
    path = save_model(model, tmp_path / "ctx.ckpt")
    loaded, _ = load_checkpoint(path)
    assert loaded.config() == model.config()
    for k, v in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v), k
    raw, _ = model.preprocess(demos[:2], context={"object": ctx[:2]})
    obs, at = {"tactile": raw[:, -1, :3], "arm": raw[:, 0, 5:]}, {"tactile": -1, "arm": 0}
    a = model.condition(obs, at=at, context={"object": ctx[:2]})
    b = loaded.condition(obs, at=at, context={"object": ctx[:2]})
    assert torch.equal(a.mean, b.mean) and torch.equal(a.variance, b.variance)
    bad = dict(model.state_dict())
    bad.pop("ctx_scale")
    with pytest.raises(ValueError, match="missing keys"):
        loaded.validate_state_dict(bad)
    bad = dict(model.state_dict(), ctx_scale=-model.ctx_scale)
    with pytest.raises(ValueError, match="ctx_scale"):
        loaded.validate_state_dict(bad)


# The library before context existed: a model without context must fit and condition exactly
# as it did there.
REFERENCE_COMMIT = "e81d51f"
_REFERENCE_SCRIPT = textwrap.dedent("""
    import sys, torch
    sys.path.insert(0, sys.argv[2])
    from small_data import _small_demos
    from tacpromp_torch import TacProMPMixture
    torch.set_num_threads(1)
    demos = _small_demos(n=15)
    m = TacProMPMixture(2, {"tactile": 3, "hand": 2, "arm": 7}, num_basis=8, num_steps=40,
                        seed=3).fit(demos)
    out = {k: v for k, v in m.state_dict().items()}
    # a buffer at the reference commit, derived (formed when read) since: read it in both
    out["prior_var"] = m.prior_var
    raw, _ = m.preprocess(demos[:3])
    p = m.condition({"tactile": raw[:, -1, :3], "arm": raw[:, -1, 5:]})
    q = m.condition({"tactile": raw[:, [4, 30], :3]}, at=[4, 30], mixture=True)
    out.update(mean=p.mean, var=p.variance, probs=p.component_probs, mmean=q.mean, mvar=q.variance)
    torch.save(out, sys.argv[1])
""")


@pytest.mark.slow
def test_no_context_model_is_bit_identical_to_the_library_before_context(tmp_path):
    """A model without context fits and conditions as the library before context did
    (e81d51f): the fitted state and the posterior to 1e-12 of each array's magnitude (slow: two
    fresh interpreters, ~10 s). The fitted state was bit-identical until the fit's own speed
    changes of 2026-12-16 (the weights by one matmul and solve; db9a89f's SVD of the (N, P)
    weights): they moved it in the last bits (the span's factor by 1e-13, the component
    covariances by 1e-12 of 16, the means by 2e-11 of 1e4; found 2026-12-22, when this slow
    test was run again after a week out of CI). Since 2026-12-22 #15 the span's SVD is taken of
    the tall transpose (twice as fast): its directions may come with the other sign, so the
    reference's factor columns and core covariances are taken in the signs of today's span
    (U D and D C D, D = diag(+-1): the same model) before they are compared."""
    root = Path(__file__).resolve().parents[2]
    ref = tmp_path / "ref"
    ref.mkdir()
    archive = subprocess.run(["git", "-C", str(root), "archive", REFERENCE_COMMIT,
                              "tacpromp_torch"], capture_output=True)
    if archive.returncode != 0:
        pytest.skip(f"reference commit {REFERENCE_COMMIT} not available: "
                    f"{archive.stderr.decode()[:200]}")
    subprocess.run(["tar", "-x", "-C", str(ref)], input=archive.stdout, check=True)
    script = tmp_path / "ref.py"
    script.write_text(_REFERENCE_SCRIPT)
    results = {}
    for name, path in (("before", ref), ("now", root)):
        env = {"PYTHONPATH": str(path), "PATH": "/usr/bin:/bin"}
        subprocess.run([sys.executable, str(script), str(tmp_path / f"{name}.pt"),
                        str(Path(__file__).parent)], check=True, env=env, cwd=tmp_path)
        results[name] = torch.load(tmp_path / f"{name}.pt")
    assert sorted(results["before"]) == sorted(results["now"])
    before, now = results["before"], results["now"]
    signs = torch.sign((before["factor"] * now["factor"]).sum(0))           # (r,): +-1
    assert bool((signs != 0).all())
    before["factor"] = before["factor"] * signs
    before["core"] = before["core"] * signs[:, None] * signs[None, :]
    for k, v in results["before"].items():
        # the posterior is computed in the span since, the fit rounds otherwise since
        # 2026-12-16: equal to 1e-12 of each array's magnitude (posterior variances cancel:
        # prior minus reduction)
        assert results["now"][k].shape == v.shape, k
        torch.testing.assert_close(results["now"][k], v, rtol=1e-12,
                                   atol=1e-12 * float(v.abs().max()), msg=k)


def test_recursive_conditioning_equals_all_at_once(fitted):
    model, demos, ctx = fitted
    raw, _ = model.preprocess(demos[:2])
    s, a0, h = raw[:, -1, :3], raw[:, 0, 5:], raw[:, [10, 20], 3:5]
    once = model.condition({"tactile": s, "arm": a0, "hand": h},
                           at={"tactile": -1, "arm": 0, "hand": [10, 20]},
                           context={"object": ctx[:2]})
    step = model.condition({"tactile": s}, at=-1)
    step = step.condition({"hand": h[:, 0]}, at=10, context={"object": ctx[:2]})
    step = step.condition({"arm": a0, "hand": h[:, 1:]}, at={"arm": 0, "hand": [20]})
    torch.testing.assert_close(step.mean, once.mean, atol=1e-12, rtol=1e-12)
    torch.testing.assert_close(step.variance, once.variance, atol=1e-12, rtol=1e-12)
    torch.testing.assert_close(step.component_probs, once.component_probs)
    # from the prior
    prior = model.condition({})
    torch.testing.assert_close(prior.condition({}, context={"object": ctx[0]}).mean,
                               model.condition({}, context={"object": ctx[0]}).mean)
    with pytest.raises(ValueError, match="already observed"):
        step.condition({}, context={"object": ctx[:2]})


def test_moment_matched_mixture_with_context_matches_dense_reference(fitted, block_basis):
    model, demos, ctx = fitted
    raw, _ = model.preprocess(demos[:1])
    items = [("tactile", [39]), ("arm", [0])]
    values = [raw[0, [39], :3], raw[0, [0], 5:]]
    post = model.condition({"tactile": values[0][0], "arm": values[1][0]},
                           at={"tactile": -1, "arm": 0}, context={"object": ctx[0]},
                           mixture=True)
    h, noise = _explicit_h(model, items, [0, 1, 2])
    ref = _dense_posterior(model, h, noise, _normalised_targets(model, items, values, [0, 1, 2],
                                                                ctx[0]))
    logits = np.array([r[0] for r in ref]) + model.log_weights.numpy()
    probs = np.exp(logits - scipy.special.logsumexp(logits))
    psi = block_basis(model)
    p = model.num_weights
    means = np.stack([(psi @ r[1][:p]) for r in ref])                      # (C, T*D)
    mean_ref = (probs[:, None] * means).sum(0).reshape(model.num_steps, -1)
    sc, off = model.scale.numpy(), model.offset.numpy()
    mean = (post.mean.numpy() - off) / sc
    np.testing.assert_allclose(mean[:, :8], mean_ref[:, :8], atol=1e-8)


@pytest.mark.parametrize("frame", ["world", "object", "start_object"])
def test_one_component_mixture_flag_changes_nothing(frame):
    demos, ctx = _context_demos()
    model = _model(TacProMP, arm_frame=frame).fit(demos, context={"object": ctx})
    raw, _ = model.preprocess(demos[:2], context={"object": ctx[:2]})
    obs, at = {"tactile": raw[:, -1, :3], "arm": raw[:, 0, 5:]}, {"tactile": -1, "arm": 0}
    a = model.condition(obs, at=at, context={"object": ctx[:2]})
    b = model.condition(obs, at=at, context={"object": ctx[:2]}, mixture=True)
    torch.testing.assert_close(a.mean, b.mean, atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(a.variance, b.variance, atol=1e-10, rtol=1e-10)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_context_conditioning_on_cuda_equals_cpu(fitted):
    model, demos, ctx = fitted
    raw, _ = model.preprocess(demos[:2])
    obs, at = {"tactile": raw[:, -1, :3], "arm": raw[:, 0, 5:]}, {"tactile": -1, "arm": 0}
    cpu = model.condition(obs, at=at, context={"object": ctx[:2]})
    gpu_model = copy.deepcopy(model).cuda()
    gpu = gpu_model.condition({k: v.cuda() for k, v in obs.items()}, at=at,
                              context={"object": ctx[:2].cuda()})
    assert gpu.mean.is_cuda
    torch.testing.assert_close(gpu.mean.cpu(), cpu.mean, atol=1e-9, rtol=1e-9)
    torch.testing.assert_close(gpu.variance.cpu(), cpu.variance, atol=1e-9, rtol=1e-9)


def test_per_call_noise_matches_dense_reference(fitted):
    model, demos, ctx = fitted
    raw, _ = model.preprocess(demos[:1])
    items = [("tactile", [39]), ("arm", [0])]
    values = [raw[0, [39], :3], raw[0, [0], 5:]]
    post = model.condition({"tactile": values[0][0], "arm": values[1][0]},
                           at={"tactile": -1, "arm": 0}, context={"object": ctx[0]},
                           noise={"arm": 1e-7})
    h, noise = _explicit_h(model, items, [0, 1, 2])
    noise[3:10] = 1e-7
    ref = _dense_posterior(model, h, noise, _normalised_targets(model, items, values, [0, 1, 2],
                                                                ctx[0]))
    d = int(post.component)
    np.testing.assert_allclose(post.weights_mean.numpy(), ref[d][1], atol=1e-8)
    np.testing.assert_allclose(post.log_marginal.numpy(), [r[0] for r in ref], atol=1e-7)
    with pytest.raises(ValueError, match="not observed"):
        model.condition({"tactile": values[0][0]}, noise={"arm": 1e-6})
    with pytest.raises(ValueError, match="finite number"):
        model.condition({"tactile": values[0][0]}, noise={"tactile": 0.0})
    # a model without context: per-call noise takes the general path, same maths
    again = post.condition({"hand": raw[0, 5, 3:5]}, at=5)
    once = model.condition({"tactile": values[0][0], "arm": values[1][0], "hand": raw[0, 5, 3:5]},
                           at={"tactile": -1, "arm": 0, "hand": 5}, context={"object": ctx[0]},
                           noise={"arm": 1e-7})
    torch.testing.assert_close(again.mean, once.mean, atol=1e-12, rtol=1e-12)


# a demo's raw arm pose differs from its basis fit by more than a 1e-6 noise: flagged, expected
@pytest.mark.filterwarnings("ignore::tacpromp_torch.ExtrapolationWarning")
def test_recursion_keeps_one_noise_per_group(fitted):
    model, demos, ctx = fitted
    raw, _ = model.preprocess(demos[:1])
    post = model.condition({"arm": raw[0, 0, 5:]}, at={"arm": 0}, noise={"arm": 1e-6})
    with pytest.raises(ValueError, match="one noise per group"):
        post.condition({"arm": raw[0, 3, 5:]}, at={"arm": 3})
    with pytest.raises(ValueError, match="not observed in this call"):
        post.condition({"tactile": raw[0, -1, :3]}, noise={"arm": 1e-6})
    same = post.condition({"arm": raw[0, 3, 5:]}, at={"arm": 3}, noise={"arm": 1e-6})
    once = model.condition({"arm": raw[0, [0, 3], 5:]}, at={"arm": [0, 3]}, noise={"arm": 1e-6})
    torch.testing.assert_close(same.mean, once.mean, atol=1e-12, rtol=1e-12)


def test_select_picks_the_component_on_a_subset(fitted):
    model, demos, ctx = fitted
    raw, _ = model.preprocess(demos[:3])
    s, a0 = raw[:, -1, :3], raw[:, 0, 5:]
    at = {"tactile": -1, "arm": 0}
    post = model.condition({"tactile": s, "arm": a0}, at=at, context={"object": ctx[:3]},
                           select=["tactile", "object"])
    sub = model.condition({"tactile": s}, at={"tactile": -1}, context={"object": ctx[:3]})
    torch.testing.assert_close(post.component_probs, sub.component_probs)
    assert torch.equal(post.component, sub.component)
    full = model.condition({"tactile": s, "arm": a0}, at=at, context={"object": ctx[:3]})
    torch.testing.assert_close(post.log_marginal, full.log_marginal)
    # the posterior itself is everything conditioned on d*: the dense reference of that component
    items = [("tactile", [39]), ("arm", [0])]
    h, noise = _explicit_h(model, items, [0, 1, 2])
    for i in range(3):
        y = _normalised_targets(model, items, [s[i:i + 1], a0[i:i + 1]], [0, 1, 2], ctx[i])
        ref = _dense_posterior(model, h, noise, y)[int(post.component[i])]
        np.testing.assert_allclose(post.weights_mean[i].numpy(), ref[1], atol=1e-8)
    legacy = model.condition({"tactile": s}, select=["tactile"])
    assert torch.equal(legacy.component, model.condition({"tactile": s}).component)
    with pytest.raises(ValueError, match="not observed"):
        model.condition({"tactile": s}, select=["hand"])
    with pytest.raises(ValueError, match="list of observed"):
        model.condition({"tactile": s}, select="tactile")
