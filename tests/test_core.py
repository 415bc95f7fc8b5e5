"""Core model against independent references (numpy / scipy / scikit-learn) and properties."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import torch
from hypothesis import given, settings, strategies as st

from tacpromp_torch import TacProMP, TacProMPMixture, loocv_rmse
from tacpromp_torch.basis import fit_weights, gaussian_basis, phase, resample
from tacpromp_torch.em import fit_gmm
from tacpromp_torch.synthetic import multimodal_demos

torch.set_num_threads(1)
SMALL = {"tactile": 3, "hand": 2, "arm": 7}
SMALL_NOISE = {"tactile": 1e-2, "hand": 1e-3, "arm": 1e-4}


def small_demos(n=12, t=40, seed=0):
    """Smooth random demos for the SMALL layout, arm = position + unit quaternion."""
    g = torch.Generator().manual_seed(seed)
    s = torch.linspace(0, 1, t, dtype=torch.float64)
    out = []
    for _ in range(n):
        amp = torch.randn(12, generator=g, dtype=torch.float64)
        freq = 1 + torch.rand(12, generator=g, dtype=torch.float64) * 2
        base = amp * torch.sin(freq * 3 * s[:, None])
        base[:, :3] *= 1000  # tactile in mN
        q = torch.randn(4, generator=g, dtype=torch.float64) + torch.tensor([3., 0, 0, 0])
        quat = q + 0.3 * s[:, None] * torch.randn(4, generator=g, dtype=torch.float64)
        quat = quat / quat.norm(dim=-1, keepdim=True)
        out.append(torch.cat([base[:, :8], quat], 1))
    return torch.stack(out)


@pytest.fixture(scope="module")
def fitted_small():
    demos = small_demos()
    model = TacProMP(SMALL, SMALL_NOISE, num_basis=8, num_steps=40).fit(demos)
    return model, demos


def dense_prior(model, comp=0):
    """Dense weight mean and covariance (numpy) built from the model's buffers."""
    u = model.factor.numpy()
    p = u.shape[0]
    cov = u @ model.core[comp].numpy() @ u.T + float(model.sigma2) * (np.eye(p) - u @ u.T)
    return model.mean[comp].numpy(), cov


def block_basis(model):
    """Dense block-diagonal Psi of eq. (2): (T*D, D*K), rows t-major."""
    phi = model.basis.numpy()
    d = model.num_channels
    return np.kron(phi, np.eye(d)) @ _perm(d, phi.shape[1])


def _perm(d, k):
    # kron(phi, I_d) has columns ordered (k, d); weights are ordered (d, k).
    perm = np.zeros((k * d, d * k))
    for di in range(d):
        for ki in range(k):
            perm[ki * d + di, di * k + ki] = 1
    return perm


# ---------------------------------------------------------------- basis and weights
def test_basis_is_normalised_and_weights_match_numpy_lstsq():
    phi = gaussian_basis(phase(60), 10)
    assert torch.allclose(phi.sum(-1), torch.ones(60, dtype=torch.float64))
    y = torch.randn(5, 60, 4, dtype=torch.float64)
    lam = 1e-3
    w = fit_weights(y, phi, lam)                       # (N, D, K)
    a = np.vstack([phi.numpy(), np.sqrt(lam) * np.eye(10)])
    for n in range(5):
        for d in range(4):
            rhs = np.concatenate([y[n, :, d].numpy(), np.zeros(10)])
            ref = np.linalg.lstsq(a, rhs, rcond=None)[0]
            np.testing.assert_allclose(w[n, d].numpy(), ref, rtol=1e-7, atol=1e-9)


def test_resample_maps_demos_of_different_length_to_phase():
    a = torch.linspace(0, 1, 17, dtype=torch.float64)[:, None].repeat(1, 2)
    b = torch.linspace(0, 1, 301, dtype=torch.float64)[:, None].repeat(1, 2)
    out = resample([a, b], 50)
    ref = torch.linspace(0, 1, 50, dtype=torch.float64)
    assert torch.allclose(out[0, :, 0], ref) and torch.allclose(out[1, :, 1], ref)


# ---------------------------------------------------------------- single primitive
def test_weight_covariance_is_sample_covariance_plus_loading(fitted_small):
    model, demos = fitted_small
    raw, normalised = model.preprocess(demos)
    phi = model.basis.numpy()
    w = np.stack([[np.linalg.solve(phi.T @ phi + model.ridge * np.eye(8),
                                   phi.T @ normalised[n, :, d].numpy())
                   for d in range(12)] for n in range(len(demos))]).reshape(len(demos), -1)
    mean, cov = dense_prior(model)
    np.testing.assert_allclose(mean, w.mean(0), atol=1e-9)
    ref = np.cov(w.T, bias=True) + model.reg * np.eye(w.shape[1])
    np.testing.assert_allclose(cov, ref, atol=1e-9)


def test_conditioning_matches_dense_gaussian_conditioning(fitted_small):
    model, demos = fitted_small
    mean_w, cov_w = dense_prior(model)
    psi = block_basis(model)                           # (T*D, P)
    t, d = model.num_steps, model.num_channels
    mu_y, cov_y = psi @ mean_w, psi @ cov_w @ psi.T
    steps = [10, 39]
    target = demos[3][steps][:, :3] + 50.0             # raw mN
    post = model.condition({"tactile": target}, at=steps)
    scale, offset = model.scale.numpy(), model.offset.numpy()
    y = ((target.numpy() - offset[:3]) / scale[:3]).reshape(-1)
    rows = np.array([s * d + c for s in steps for c in range(3)])
    s_oo = cov_y[np.ix_(rows, rows)] + np.diag(np.tile(np.full(3, 1e-2), len(steps)))
    gain = scipy.linalg.solve(s_oo, cov_y[rows], assume_a="pos").T     # (T*D, m)
    mu_post = (mu_y + gain @ (y - mu_y[rows])).reshape(t, d)
    var_post = np.diag(cov_y - gain @ cov_y[rows]).reshape(t, d)
    mean = post.mean.numpy().copy()
    mean = (mean - offset) / scale
    # the orientation is normalised in the output: compare positions, hand and tactile exactly
    np.testing.assert_allclose(mean[:, :8], mu_post[:, :8], atol=1e-8)
    q = mu_post[:, 8:]
    np.testing.assert_allclose(mean[:, 8:], q / np.linalg.norm(q, axis=1, keepdims=True),
                               atol=1e-8)
    np.testing.assert_allclose(post.variance.numpy() / scale ** 2, var_post, atol=1e-9)
    # posterior over weights, eq. (7)
    h = psi[rows]
    s = h @ cov_w @ h.T + np.diag(np.tile(np.full(3, 1e-2), len(steps)))
    l_gain = cov_w @ h.T @ np.linalg.solve(s, np.eye(len(rows)))
    np.testing.assert_allclose(post.weight_covariance().numpy(), cov_w - l_gain @ h @ cov_w,
                               atol=1e-9)


def test_marginal_likelihood_matches_scipy(fitted_small):
    from scipy.stats import multivariate_normal
    model, demos = fitted_small
    mean_w, cov_w = dense_prior(model)
    psi = block_basis(model)
    rows = np.array([39 * model.num_channels + c for c in range(3)])
    h = psi[rows]
    target = demos[5][-1, :3]
    post = model.condition({"tactile": target})
    y = (target.numpy() - model.offset.numpy()[:3]) / model.scale.numpy()[:3]
    ref = multivariate_normal(h @ mean_w, h @ cov_w @ h.T + 1e-2 * np.eye(3)).logpdf(y)
    assert float(post.log_marginal[0]) == pytest.approx(ref, abs=1e-8)


def test_one_at_a_time_equals_all_at_once(fitted_small):
    """The paper's online recursive form: condition, use the posterior as the next prior."""
    model, demos = fitted_small
    mean_w, cov_w = dense_prior(model)
    psi = block_basis(model)
    d = model.num_channels
    steps = [5, 20, 39]
    target = demos[2][steps][:, :3]
    y = (target.numpy() - model.offset.numpy()[:3]) / model.scale.numpy()[:3]
    mu, cov = mean_w.copy(), cov_w.copy()
    for i, s in enumerate(steps):                     # recursive, one step at a time
        h = psi[[s * d + c for c in range(3)]]
        sm = h @ cov @ h.T + 1e-2 * np.eye(3)
        gain = cov @ h.T @ np.linalg.inv(sm)
        mu = mu + gain @ (y[i] - h @ mu)
        cov = cov - gain @ h @ cov
    post = model.condition({"tactile": target}, at=steps)
    np.testing.assert_allclose(post.weights_mean.numpy(), mu, atol=1e-8)
    np.testing.assert_allclose(post.weight_covariance().numpy(), cov, atol=1e-8)


@settings(max_examples=25, deadline=None)
@given(step=st.integers(0, 39), shift=st.floats(-3000, 3000), group=st.sampled_from(
    ["tactile", "hand", "arm"]))
def test_conditioning_never_increases_variance(fitted_small, step, shift, group):
    model, demos = fitted_small
    prior = model.condition({})
    value = demos[0][step, model.layout.slices[group]] + shift * (group == "tactile")
    post = model.condition({group: value}, at=step)
    assert bool((post.variance <= prior.variance + 1e-12).all())
    assert bool(torch.isfinite(post.mean).all())


def test_conditioning_on_nothing_is_the_prior(fitted_small):
    model, _ = fitted_small
    mean, var = model.trajectory_distribution()
    post = model.condition({})
    assert torch.equal(post.mean, mean[0]) and torch.equal(post.variance, var[0])


@settings(max_examples=10, deadline=None)
@given(b=st.integers(1, 6), seed=st.integers(0, 1000))
def test_batched_equals_looped(b, seed):
    demos, _, _ = multimodal_demos(6, 3, seed=1)
    model = TacProMPMixture(3, num_basis=10, num_steps=50, seed=0).fit(demos)
    g = torch.Generator().manual_seed(seed)
    targets = torch.stack([demos[int(i)][-1, :15] for i in torch.randint(0, 18, (b,),
                                                                            generator=g)])
    post = model.condition({"tactile": targets})
    for i in range(b):
        single = model.condition({"tactile": targets[i]})
        assert torch.allclose(post.mean[i], single.mean, atol=1e-10)
        assert torch.allclose(post.variance[i], single.variance, atol=1e-12)
        assert int(post.component[i]) == int(single.component)


def test_float32_close_to_float64_and_dtype_follows():
    import copy
    demos, _, _ = multimodal_demos(8, 3, seed=2)
    m64 = TacProMPMixture(3, num_basis=10, num_steps=50).fit(demos)
    m32 = copy.deepcopy(m64).float()
    s = demos[4][-1, :15]
    p64, p32 = m64.condition({"tactile": s}), m32.condition({"tactile": s.float()})
    assert p32.mean.dtype == torch.float32 and p64.mean.dtype == torch.float64
    assert int(p32.component) == int(p64.component)
    scale = p64.mean.abs().amax(0) + 1e-3
    assert bool(((p32.mean.double() - p64.mean).abs() <= 1e-4 * scale).all())
    # fitting on float32 demos gives a float32 model with (nearly) the same posterior
    f32 = TacProMPMixture(3, num_basis=10, num_steps=50).fit([d.float() for d in demos])
    assert f32.mean.dtype == torch.float32 and f32.basis.dtype == torch.float32
    q = f32.condition({"tactile": s.float()})
    assert q.mean.dtype == torch.float32
    assert bool(((q.mean.double() - p64.mean).abs() <= 1e-3 * scale).all())


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_follows_the_inputs():
    demos, _, _ = multimodal_demos(8, 3, seed=2)
    model = TacProMPMixture(3, num_basis=10, num_steps=50).fit([d.cuda() for d in demos])
    post = model.condition({"tactile": demos[0][-1, :15].cuda()})
    assert post.mean.is_cuda
    cpu = TacProMPMixture(3, num_basis=10, num_steps=50).fit(demos)
    assert torch.allclose(post.mean.cpu(), cpu.condition({"tactile": demos[0][-1, :15]}).mean,
                          atol=1e-6)


def test_autograd_reaches_the_tactile_target(fitted_small):
    model, demos = fitted_small
    s = demos[1][-1, :3].clone().requires_grad_(True)

    def f(x):
        return model.condition({"tactile": x}).mean[:, 3:8]

    assert torch.autograd.gradcheck(f, (s,), eps=1e-3, atol=1e-6)


def test_state_dict_round_trip_gives_the_same_posterior(fitted_small):
    model, demos = fitted_small
    twin = TacProMP(**{k: v for k, v in model.config().items()})
    twin.load_state_dict(model.state_dict())
    s = demos[0][-1, :3]
    a, b = model.condition({"tactile": s}), twin.condition({"tactile": s})
    assert torch.equal(a.mean, b.mean) and torch.equal(a.variance, b.variance)


def test_constant_tactile_channel_does_not_divide_by_zero():
    demos = small_demos()
    demos[..., 1] = 0.0                               # a finger that never touches
    model = TacProMP(SMALL, SMALL_NOISE, num_basis=8, num_steps=40).fit(demos)
    post = model.condition({"tactile": demos[0, -1, :3]})
    assert bool(torch.isfinite(post.mean).all()) and bool(torch.isfinite(post.variance).all())


def test_quaternion_sign_flips_do_not_change_the_fit():
    demos = small_demos()
    flipped = demos.clone()
    flipped[::2, :, 8:] *= -1                        # q and -q: the same rotations
    flipped[1, 20:, 8:] *= -1                        # a sign jump inside one demo
    a = TacProMP(SMALL, SMALL_NOISE, num_basis=8, num_steps=40).fit(demos)
    b = TacProMP(SMALL, SMALL_NOISE, num_basis=8, num_steps=40).fit(flipped)
    s = demos[0, -1, :3]
    pa, pb = a.condition({"tactile": s}), b.condition({"tactile": s})
    assert torch.allclose(pa.mean, pb.mean, atol=1e-9)
    assert torch.allclose(pa.mean[:, 8:].norm(dim=-1), torch.ones(40, dtype=torch.float64))


# ---------------------------------------------------------------- mixture
@pytest.mark.filterwarnings("ignore::sklearn.exceptions.ConvergenceWarning")
def test_em_matches_sklearn_gaussian_mixture():
    from sklearn.mixture import GaussianMixture
    g = torch.Generator().manual_seed(0)
    centres = torch.tensor([[0., 0, 0], [4, 0, 1], [0, 5, -2]], dtype=torch.float64)
    labels = torch.arange(3).repeat_interleave(80)
    x = centres[labels] + torch.randn(240, 3, generator=g, dtype=torch.float64) * \
        torch.tensor([1.0, 0.5, 1.5], dtype=torch.float64)
    init = torch.nn.functional.one_hot((labels + (torch.arange(240) % 7 == 0)) % 3, 3)
    init = init.to(torch.float64)
    # tol=0: both run exactly 40 iterations (their stopping rules differ)
    ours = fit_gmm(x[None], None, 3, cov_model="full", reg=1e-6, max_iter=40, tol=0.0,
                   init_resp=init[None])
    xn, rn = x.numpy(), init.numpy()
    nk = rn.sum(0)
    means0 = rn.T @ xn / nk[:, None]
    covs0 = np.stack([((rn[:, k, None] * (xn - means0[k])).T @ (xn - means0[k])) / nk[k]
                      + 1e-6 * np.eye(3) for k in range(3)])
    sk = GaussianMixture(3, covariance_type="full", reg_covar=1e-6, tol=0.0, max_iter=40,
                         weights_init=nk / 240, means_init=means0,
                         precisions_init=np.linalg.inv(covs0)).fit(xn)
    np.testing.assert_allclose(ours.means[0].numpy(), sk.means_, atol=1e-6)
    np.testing.assert_allclose(ours.covs[0].numpy(), sk.covariances_, atol=1e-6)
    np.testing.assert_allclose(ours.log_weights[0].exp().numpy(), sk.weights_, atol=1e-6)
    assert float(ours.log_likelihood[0]) == pytest.approx(sk.score(xn), abs=1e-6)


def test_em_is_deterministic_under_a_seed():
    demos, _, _ = multimodal_demos(6, 3, seed=3)
    a = TacProMPMixture(4, num_basis=10, num_steps=50, seed=7).fit(demos)
    b = TacProMPMixture(4, num_basis=10, num_steps=50, seed=7).fit(demos)
    assert torch.equal(a.mean, b.mean) and torch.equal(a.core, b.core)


@pytest.fixture(scope="module")
def multimodal():
    train, labels, _ = multimodal_demos(20, 3, seed=0)
    test, test_labels, _ = multimodal_demos(10, 3, seed=99)
    return train, labels, test, test_labels


def test_mixture_recognises_modes_and_beats_a_single_primitive(multimodal):
    train, labels, test, test_labels = multimodal
    mix = TacProMPMixture(6, seed=0).fit(train)
    single = TacProMP().fit(train)
    # which mode does each component stand for? (training labels, evaluation only)
    resp = mix.responsibilities(train).argmax(-1)
    comp_mode = {int(c): int(torch.mode(labels[resp == c]).values) for c in resp.unique()}
    targets = torch.stack([d[-1, :15] for d in test])
    post_mix = mix.condition({"tactile": targets})
    post_one = single.condition({"tactile": targets})
    recognised = [comp_mode.get(int(c), -1) for c in post_mix.component]
    assert recognised == test_labels.tolist()
    truth = mix.preprocess(test)[0]
    arm = slice(20, 23)
    rmse_mix = ((post_mix.mean[:, :, arm] - truth[:, :, arm]) ** 2).sum(-1).mean(-1).sqrt()
    rmse_one = ((post_one.mean[:, :, arm] - truth[:, :, arm]) ** 2).sum(-1).mean(-1).sqrt()
    # the whole path (its start is random and unpredictable from touch) and the grasp pose
    assert float(rmse_mix.mean()) < 0.7 * float(rmse_one.mean())
    grasp_mix = (post_mix.mean[:, -1, arm] - truth[:, -1, arm]).norm(dim=-1)
    grasp_one = (post_one.mean[:, -1, arm] - truth[:, -1, arm]).norm(dim=-1)
    assert float(grasp_mix.mean()) < 0.3 * float(grasp_one.mean())


def test_loocv_rmse_drops_with_components(multimodal):
    train = multimodal[0][::2]
    scores = loocv_rmse(train, n_components=[1, 3], num_basis=20, num_steps=60)
    assert set(scores) == {1, 3}
    assert scores[3][0] < scores[1][0]


def test_loocv_fold_equals_a_separate_fit(multimodal):
    """A batched LOOCV fold predicts what fitting on the other demos and conditioning gives."""
    from tacpromp_torch.selection import loocv
    train = multimodal[0][::3]
    kw = dict(num_basis=12, num_steps=50, scale_groups=())  # no data-dependent scaling
    res = loocv(train, [1], **kw)
    for i in (0, 5):
        rest = [d for j, d in enumerate(train) if j != i]
        model = TacProMP(**kw).fit(rest)
        post = model.condition({"tactile": train[i][-1, :15]})
        assert torch.allclose(res.predictions[1][i], post.mean, atol=1e-8)
        truth = model.preprocess([train[i]])[0][0]
        robot = slice(15, 27)
        err = ((post.mean[:, robot] - truth[:, robot]) ** 2).sum(-1).mean().sqrt()
        assert float(res.errors[1][i]) == pytest.approx(float(err), abs=1e-8)


# ---------------------------------------------------------------- bad input
@pytest.mark.parametrize("make, match", [
    (lambda d: d[:, :, :26], "channels"),
    (lambda d: d.index_put_((torch.tensor(0), torch.tensor(3), torch.tensor(2)),
                            torch.tensor(float("nan"), dtype=torch.float64)), "NaN"),
    (lambda d: [x for x in d[:, :1]], "at least 2"),
    (lambda d: d[:2], "components"),
    (lambda d: d[0], "one array"),
])
def test_bad_demos_give_clear_errors(make, match):
    demos = torch.stack(multimodal_demos(2, 3, seed=0, length_range=(50, 50))[0])
    with pytest.raises(ValueError, match=match):
        TacProMPMixture(3, num_basis=8, num_steps=30).fit(make(demos.clone()))


def test_bad_observations_give_clear_errors(fitted_small):
    model, demos = fitted_small
    s = demos[0, -1, :3]
    with pytest.raises(ValueError, match="unknown channel group"):
        model.condition({"tacticle": s})
    with pytest.raises(ValueError, match="out of range"):
        model.condition({"tactile": s}, at=40)
    with pytest.raises(ValueError, match="shape"):
        model.condition({"tactile": s[:2]})
    with pytest.raises(ValueError, match="NaN"):
        model.condition({"tactile": torch.tensor([1.0, float("nan"), 0.0])})
    with pytest.raises(ValueError, match="shape"):
        model.condition({"tactile": s}, at=[1, 2])
    with pytest.raises(TypeError):
        model.fit("not demos")
    with pytest.raises(RuntimeError, match="not fitted"):
        TacProMP().condition({"tactile": torch.zeros(15)})


def test_joint_angles_in_a_quaternion_group_are_refused():
    demos = small_demos()
    demos[..., 8:] = 2.0                              # joints, not a quaternion
    with pytest.raises(ValueError, match="orientation=None"):
        TacProMP(SMALL, SMALL_NOISE, num_basis=8, num_steps=40).fit(demos)
    TacProMP(SMALL, SMALL_NOISE, num_basis=8, num_steps=40, orientation=None).fit(demos)


def test_rank_limit_is_probabilistic_pca_of_the_weights():
    demos, _, _ = multimodal_demos(10, 3, seed=4)
    model = TacProMP(num_basis=6, num_steps=40, max_rank=5).fit(demos)
    raw, normalised = model.preprocess(demos)
    w = model.weights(normalised).numpy()
    lam = np.linalg.eigvalsh(np.cov(w.T, bias=True))[::-1]
    p, q = w.shape[1], 5
    extra = lam[q:].sum() / (p - q)
    _, cov = dense_prior(model)
    got = np.linalg.eigvalsh(cov)[::-1]
    np.testing.assert_allclose(got[:q], lam[:q] + model.reg, rtol=1e-8)
    np.testing.assert_allclose(got[q:], model.reg + extra, rtol=1e-6)


def test_grasps_180_degrees_apart_keep_one_sign_each():
    """A global reference splits a grasp rotated ~180 deg from it between q and -q."""
    from tacpromp_torch.orientation import make_sign_consistent
    g = torch.Generator().manual_seed(0)
    a = torch.tensor([0.27, 0.27, 0.65, -0.65], dtype=torch.float64)
    b = torch.tensor([0.65, -0.65, 0.27, 0.27], dtype=torch.float64)   # a . b ~ 0
    finals = torch.stack([a] * 5 + [b] * 5) + 0.05 * torch.randn(10, 4, generator=g,
                                                                  dtype=torch.float64)
    finals = finals / finals.norm(dim=-1, keepdim=True)
    flips = torch.tensor([1., -1, 1, -1, 1, -1, 1, 1, -1, -1], dtype=torch.float64)
    q = (finals * flips[:, None])[:, None, :].repeat(1, 3, 1)
    aligned, ref = make_sign_consistent(q)
    for group in (slice(0, 5), slice(5, 10)):
        dots = ref[group] @ ref[group].T
        assert bool((dots > 0).all())
    # new demos follow the nearest reference
    new, _ = make_sign_consistent(-q[7:8], ref)
    assert float(new[0, -1] @ ref[7]) > 0


def test_loocv_update_is_close_to_refitting_every_fold(multimodal):
    from tacpromp_torch.selection import loocv
    train = multimodal[0][::2]
    kw = dict(num_basis=15, num_steps=50)
    upd = loocv(train, [1, 3], method="update", **kw).summary()
    ref = loocv(train, [1, 3], method="refit", **kw).summary()
    assert upd[1][0] == pytest.approx(ref[1][0], rel=1e-9)        # exact for one component
    assert upd[3][0] == pytest.approx(ref[3][0], rel=0.05)
