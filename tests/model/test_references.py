"""Independent references for what mutation testing found untested: min-max
scaling (eq. 13), the basis (eq. 2), conditioning on several groups at several steps (eq. 7),
posterior samples, the prior of condition({}), checkpoints against the trained model, quaternion
signs against the true orientation and the error measures (eqs. 11-12). Every reference here is
written from the formulas, not from the model's own buffers or helpers."""
from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
import scipy.stats
import torch

from tacpromp_torch import TacProMP, TacProMPMixture, atre, orientation_error, robot_rmse
from tacpromp_torch.basis import gaussian_basis, phase
from tacpromp_torch.checkpoint import load_model, save_model
from tacpromp_torch.conditioning import chi2_quantile
from tacpromp_torch.metrics import rmse
from tacpromp_torch.orientation import (axis_angle_to_quaternion, geodesic_angle,
                                        make_sign_consistent)
from tacpromp_torch.synthetic import multimodal_demos

SMALL = {"tactile": 3, "hand": 2, "arm": 7}
NOISE = {"tactile": 1e-2, "hand": 1e-3, "arm": 1e-4}


def _np_basis(t, k, width=None):
    """phi_k(z) = exp(-(z - c_k)^2 / (2 h^2)) / sum_j exp(-(z - c_j)^2 / (2 h^2)),
    c_k = k / (K - 1), h = 1 / (K - 1) by default, z = t / (T - 1)."""
    z = np.arange(t) / (t - 1)
    c = np.arange(k) / (k - 1)
    h = 1.0 / (k - 1) if width is None else width
    e = np.exp(-((z[:, None] - c[None, :]) ** 2) / (2 * h * h))
    return e / e.sum(1, keepdims=True)


@pytest.mark.parametrize("t, k, width", [(40, 8, None), (100, 15, None), (60, 10, 0.03),
                                         (50, 5, 0.5)])
def test_basis_against_the_formula(t, k, width):
    phi = gaussian_basis(phase(t), k, width).numpy()
    np.testing.assert_allclose(phi, _np_basis(t, k, width), atol=1e-15)
    model = TacProMP(SMALL, NOISE, num_basis=k, num_steps=t, basis_width=width)
    np.testing.assert_allclose(model.basis.numpy(), _np_basis(t, k, width), atol=1e-15)


def _np_resample(demo, t):
    x = np.linspace(0, 1, demo.shape[0])
    return np.stack([np.interp(np.linspace(0, 1, t), x, demo[:, c])
                     for c in range(demo.shape[1])], 1)


def test_min_max_scaling_of_eq_13_against_numpy():
    demos = multimodal_demos(4, 3, seed=3, length_range=(30, 70))[0]
    model = TacProMPMixture(2, num_basis=8, num_steps=45).fit(demos)
    raw = np.stack([_np_resample(d.numpy(), 45) for d in demos])          # (N, T, 27)
    lo = raw[..., :15].min(axis=(0, 1))
    hi = raw[..., :15].max(axis=(0, 1))
    np.testing.assert_allclose(model.offset[:15].numpy(), lo, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(model.scale[:15].numpy(), hi - lo, rtol=1e-12)
    assert torch.equal(model.offset[15:], torch.zeros(12, dtype=torch.float64))
    assert torch.equal(model.scale[15:], torch.ones(12, dtype=torch.float64))
    got_raw, normalised = model.preprocess(demos)
    np.testing.assert_allclose(got_raw[..., :23].numpy(), raw[..., :23], atol=1e-12)
    ref = (raw[..., :15] - lo) / (hi - lo)
    np.testing.assert_allclose(normalised[..., :15].numpy(), ref, atol=1e-12)
    flat = normalised[..., :15].reshape(-1, 15)
    assert torch.allclose(flat.min(0).values, torch.zeros(15, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(flat.max(0).values, torch.ones(15, dtype=torch.float64), atol=1e-12)


def _np_prior(demos, model):
    """Weight mean and covariance of a single primitive, straight from the demos: eq. (13)
    scaling, ridge weights per channel, sample covariance (1/N) plus reg I."""
    y = demos.numpy().copy()                                            # (N, T, D), T = steps
    lo, hi = y[..., :3].min(axis=(0, 1)), y[..., :3].max(axis=(0, 1))
    y[..., :3] = (y[..., :3] - lo) / (hi - lo)
    phi = _np_basis(y.shape[1], model.num_basis)
    a = phi.T @ phi + model.ridge * np.eye(model.num_basis)
    w = np.stack([np.linalg.solve(a, phi.T @ y[n]).T.reshape(-1) for n in range(len(y))])
    mu = w.mean(0)
    cov = (w - mu).T @ (w - mu) / len(w) + model.reg * np.eye(w.shape[1])
    scale = np.ones(y.shape[2])
    scale[:3] = hi - lo
    offset = np.zeros(y.shape[2])
    offset[:3] = lo
    return mu, cov, phi, offset, scale


def _dense_psi(phi, d):
    """Rows (t, c) t-major, columns (c, k) channel-major: Psi[t*D + c, c*K + k] = phi[t, k]."""
    t, k = phi.shape
    psi = np.zeros((t * d, d * k))
    for c in range(d):
        psi[c::d, c * k:(c + 1) * k] = phi
    return psi


def test_condition_on_nothing_is_the_prior_from_the_demos(small_demos, small_promp):
    demos = small_demos()
    model = small_promp().fit(demos)
    mu, cov, phi, offset, scale = _np_prior(demos, model)
    d = 12
    psi = _dense_psi(phi, d)
    mean = (psi @ mu).reshape(-1, d) * scale + offset
    var = np.diag(psi @ cov @ psi.T).reshape(-1, d) * scale ** 2
    post = model.condition({})
    np.testing.assert_allclose(post.mean[:, :8].numpy(), mean[:, :8], rtol=1e-9, atol=1e-9)
    quat = mean[:, 8:] / np.linalg.norm(mean[:, 8:], axis=1, keepdims=True)
    np.testing.assert_allclose(post.mean[:, 8:].numpy(), quat, atol=1e-9)
    np.testing.assert_allclose(post.variance.numpy(), var, rtol=1e-7, atol=1e-12)
    assert post.mahalanobis is None


def test_conditioning_on_several_groups_at_several_steps_against_dense_maths(small_demos,
                                                                           small_promp):
    demos = small_demos()
    model = small_promp().fit(demos)
    mu, cov, phi, offset, scale = _np_prior(demos, model)
    d = 12
    psi = _dense_psi(phi, d)
    steps = [3, 17, 39]
    groups = {"tactile": [0, 1, 2], "arm": [5, 6, 7]}                   # arm position
    target = {"tactile": demos[5][steps][:, :3] + 40.0, "hand": demos[2][steps][:, 3:5] + 0.1}
    groups = {"tactile": [0, 1, 2], "hand": [3, 4]}
    noise = {"tactile": 1e-2, "hand": 1e-3}
    rows, y, sigma = [], [], []
    for s_i, s in enumerate(steps):                                       # t-major
        for g in ("tactile", "hand"):
            for j, c in enumerate(groups[g]):
                rows.append(s * d + c)
                y.append((float(target[g][s_i, j]) - offset[c]) / scale[c])
                sigma.append(noise[g])
    rows, y = np.array(rows), np.array(y)
    h = psi[rows]                                                         # (m, P)
    s_oo = h @ cov @ h.T + np.diag(sigma)
    gain = scipy.linalg.solve(s_oo, h @ cov, assume_a="pos").T            # (P, m)
    w_post = mu + gain @ (y - h @ mu)
    cov_post = cov - gain @ h @ cov
    mean = (psi @ w_post).reshape(-1, d) * scale + offset
    var = np.diag(psi @ cov_post @ psi.T).reshape(-1, d) * scale ** 2
    post = model.condition(target, at=steps)
    np.testing.assert_allclose(post.weights_mean.numpy(), w_post, atol=1e-8)
    np.testing.assert_allclose(post.mean[:, :8].numpy(), mean[:, :8], atol=1e-7)
    np.testing.assert_allclose(post.variance.numpy(), var, rtol=1e-6, atol=1e-10)
    # the Mahalanobis distance of the targets under the prior predictive, by scipy
    maha = scipy.spatial.distance.mahalanobis(y, h @ mu, np.linalg.inv(s_oo))
    assert float(post.mahalanobis) == pytest.approx(maha, rel=1e-7)
    limit = scipy.stats.chi2.ppf(1 - 1e-6, len(y))
    assert post.extrapolation_threshold == pytest.approx(math.sqrt(limit), rel=1e-9)


@pytest.mark.parametrize("p, dof", [(0.5, 1), (0.999, 3), (1 - 1e-6, 15), (0.9, 60)])
def test_chi2_quantile_against_scipy(p, dof):
    assert chi2_quantile(p, dof) == pytest.approx(scipy.stats.chi2.ppf(p, dof), rel=1e-9)


def test_posterior_samples_have_the_posterior_mean_and_variance(fitted_small):
    model, demos = fitted_small
    post = model.condition({"tactile": demos[4][-1, :3]})
    n = 6000
    draws = post.sample(n, torch.Generator().manual_seed(0))              # (n, T, D)
    assert draws.shape == (n, 40, 12)
    sd = post.variance.sqrt()
    keep = slice(0, 8)                                                    # quaternions: normalised
    se = sd[:, keep] / math.sqrt(n)
    assert bool(((draws.mean(0)[:, keep] - post.mean[:, keep]).abs() <= 5 * se + 1e-9).all())
    ratio = draws.var(0)[:, keep] / post.variance[:, keep].clamp_min(1e-300)
    big = post.variance[:, keep] > 1e-8 * post.variance[:, keep].max()
    assert bool(((ratio[big] - 1).abs() < 0.12).all())
    # the observed channels at the observed step are pinned to the target (up to the noise)
    assert float(draws[:, -1, :3].std(0).max()) < 0.2 * float(model.scale[:3].min())


def test_checkpoint_round_trip_equals_the_trained_model(tmp_path, multimodal):
    train = multimodal[0][::3]
    trained = TacProMPMixture(3, num_basis=10, num_steps=40).fit(train)
    loaded = load_model(save_model(trained, tmp_path / "m.pt"))
    for name, value in trained.state_dict().items():
        assert torch.equal(loaded.state_dict()[name], value), name
    assert loaded.config() == trained.config() and loaded.history_ == trained.history_
    targets = torch.stack([d[-1, :15] for d in multimodal[2][:5]])
    a, b = trained.condition({"tactile": targets}), loaded.condition({"tactile": targets})
    for field in ("mean", "variance", "component", "component_probs", "weights_mean"):
        assert torch.equal(getattr(a, field), getattr(b, field)), field


def _orientation_demos(n=8, t=60, seed=0):
    """Demos whose orientation rotates from a start to a goal about a known axis, with the
    quaternions' signs flipped at random steps (q and -q: the same rotation)."""
    g = torch.Generator().manual_seed(seed)
    out, truth = [], []
    s = torch.linspace(0, 1, t, dtype=torch.float64)
    for _ in range(n):
        axis = torch.tensor([0.2, 1.0, 0.3], dtype=torch.float64) + \
            0.1 * torch.randn(3, generator=g, dtype=torch.float64)
        angle = 2.6 + 0.3 * float(torch.rand((), generator=g))      # near 180 deg at the end
        q = torch.stack([axis_angle_to_quaternion(axis, float(a * angle)) for a in s])
        flips = torch.where(torch.rand(t, generator=g) < 0.3, -1.0, 1.0).to(torch.float64)
        tactile = s[:, None] * torch.rand(3, generator=g, dtype=torch.float64) * 1000
        hand = s[:, None].repeat(1, 2)
        pos = s[:, None] * torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64)
        out.append(torch.cat([tactile, hand, pos, q * flips[:, None]], 1))
        truth.append(q)
    return torch.stack(out), torch.stack(truth)


def test_quaternion_signs_are_continuous_and_the_true_rotations():
    demos, truth = _orientation_demos()
    q, _ = make_sign_consistent(demos[..., 8:])
    assert bool(((q[:, 1:] * q[:, :-1]).sum(-1) > 0).all())             # no sign jump
    assert bool((geodesic_angle(q, truth) < 1e-6).all())               # same rotations
    # every demo as a whole agrees with the truth's sign (all end in one hemisphere)
    dots = (q * truth).sum(-1)
    assert bool((dots.sign() == dots[:, :1].sign()).all())


def test_predicted_orientation_follows_the_true_path():
    demos, truth = _orientation_demos()
    model = TacProMP(SMALL, NOISE, num_basis=10, num_steps=60).fit(demos[:-1])
    post = model.condition({"tactile": demos[-1, -1, :3]})
    err = geodesic_angle(post.mean[:, 8:], truth[-1])                  # (T,) rad
    assert float(err.mean()) < math.radians(10)      # 6.2 deg (a sign mix-up: tens of deg)
    assert float(err.max()) < math.radians(15)
    clean = demos.clone()
    clean[..., 8:] = truth
    ref = TacProMP(SMALL, NOISE, num_basis=10, num_steps=60).fit(clean[:-1])
    same = ref.condition({"tactile": demos[-1, -1, :3]})
    assert torch.allclose(geodesic_angle(same.mean[:, 8:], post.mean[:, 8:]),
                          torch.zeros(60, dtype=torch.float64), atol=1e-6)


# ---------------------------------------------------------------- error measures, eqs. (11-12)
def test_atre_of_eq_11_by_hand():
    desired = torch.tensor([[3.0, 4.0, 0.0], [1.0, 1.0, 1.0]])
    real = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 3.0]])
    assert float(atre(desired, real)) == pytest.approx(5.0 + 2.0)
    assert float(atre(desired, real, squared=True)) == pytest.approx(25.0 + 4.0)
    assert float(atre(desired[0], real[0])) == pytest.approx(5.0)          # one step


def test_rmse_by_hand():
    a = torch.tensor([[0.0, 0.0], [3.0, 4.0], [1.0, 0.0]])
    b = torch.zeros(3, 2)
    assert float(rmse(a, b)) == pytest.approx(math.sqrt((0 + 25 + 1) / 3))


def test_orientation_error_by_hand():
    q = torch.tensor([1.0, 0.0, 0.0, 0.0])
    r = torch.tensor([math.cos(0.25), math.sin(0.25), 0.0, 0.0])         # 0.5 rad about x
    e = math.sqrt((1 - math.cos(0.25)) ** 2 + math.sin(0.25) ** 2)
    assert float(orientation_error(q, r)) == pytest.approx(e, rel=1e-6)
    assert float(orientation_error(q, -r)) == pytest.approx(e, rel=1e-6)   # the same rotation
    assert float(orientation_error(q, r, "geodesic")) == pytest.approx(0.5, rel=1e-6)
    assert float(orientation_error(q, -r, "geodesic")) == pytest.approx(0.5, rel=1e-6)


def test_robot_rmse_of_eq_12_by_hand():
    t = 4
    desired = torch.zeros(t, 27, dtype=torch.float64)
    desired[:, 23] = 1.0                                                 # identity rotation
    real = desired.clone()
    real[:, 15:20] += torch.tensor([0.1, 0.0, 0.0, 0.0, 0.0], dtype=torch.float64)  # hand
    real[:2, 20:23] += torch.tensor([0.0, 0.3, 0.4], dtype=torch.float64)           # 0.5 m
    real[:, 23:27] = torch.tensor([math.cos(0.1), 0, 0, math.sin(0.1)], dtype=torch.float64)
    real[1, 23:27] *= -1                                                 # sign: same rotation
    out = robot_rmse(desired, real)
    assert float(out["hand"]) == pytest.approx(0.1, rel=1e-9)
    assert float(out["arm_position"]) == pytest.approx(math.sqrt(2 * 0.25 / 4), rel=1e-9)
    e = math.sqrt((1 - math.cos(0.1)) ** 2 + math.sin(0.1) ** 2)
    assert float(out["arm_orientation"]) == pytest.approx(e, rel=1e-6)
    assert float(out["arm_orientation_geodesic"]) == pytest.approx(0.2, rel=1e-6)
    joints = robot_rmse(desired, real, arm="joints")
    ref = math.sqrt(((real[:, 20:27] - desired[:, 20:27]) ** 2).sum(-1).mean())
    assert float(joints["arm_joints"]) == pytest.approx(ref, rel=1e-9)
    with pytest.raises(ValueError, match="trajectories must both be"):
        robot_rmse(desired[:, :26], real[:, :26])


def test_a_channel_that_varies_below_resolution_is_treated_as_constant():
    """eq. (13) would divide by a span of rounding noise: such a channel keeps scale 1."""
    from tacpromp_torch.scaling import fit_minmax
    x = torch.zeros(2, 5, 3, dtype=torch.float64)
    x[..., 0] = 1000.0
    x[0, 2, 0] += 1e-7                      # span 1e-7 < 1e-9 * (1 + 1000)
    x[..., 1] = torch.arange(5, dtype=torch.float64)                    # span 4
    x[..., 2] = 7.0
    x[1, 1, 2] += 1e-3                      # span 1e-3 > 1e-9 * 8: scaled
    offset, scale = fit_minmax(x, [0, 1, 2])
    assert scale.tolist() == [1.0, 4.0, pytest.approx(1e-3, rel=1e-9)]
    assert offset.tolist() == [1000.0, 0.0, 7.0]
    # just above the threshold 1e-9 * (1 + max) = 1.001e-6: scaled
    y = torch.full((1, 4, 1), 1000.0, dtype=torch.float64)
    y[0, 1, 0] += 1.0015e-6
    assert float(fit_minmax(y, [0])[1][0]) == pytest.approx(1.0015e-6, rel=1e-6)
    y[0, 1, 0] = 1000.0 + 1.0005e-6                       # just below: constant
    assert float(fit_minmax(y, [0])[1][0]) == 1.0


def test_quaternion_conversions_against_scipy():
    from scipy.spatial.transform import Rotation
    from tacpromp_torch.orientation import (make_continuous, matrix_to_quaternion,
                                            matrix_to_rotation_vector, quaternion_to_matrix,
                                            wxyz_to_xyzw, xyzw_to_wxyz)
    g = torch.Generator().manual_seed(0)
    q = torch.randn(50, 4, generator=g, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    ref = Rotation.from_quat(wxyz_to_xyzw(q).numpy())
    np.testing.assert_allclose(quaternion_to_matrix(q).numpy(), ref.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(quaternion_to_matrix(q[3].numpy()), ref[3].as_matrix(),
                               atol=1e-12)
    back = matrix_to_quaternion(torch.as_tensor(ref.as_matrix()))
    assert bool((back[:, 0] >= 0).all())
    np.testing.assert_allclose((back * q).sum(-1).abs().numpy(), np.ones(50), atol=1e-12)
    np.testing.assert_allclose(np.abs(matrix_to_quaternion(ref[7].as_matrix()) @ q[7].numpy()),
                               1.0, atol=1e-12)
    np.testing.assert_allclose(matrix_to_rotation_vector(torch.as_tensor(ref.as_matrix())),
                               ref.as_rotvec(), atol=1e-9)
    assert torch.equal(xyzw_to_wxyz(wxyz_to_xyzw(q)), q)
    # make_continuous with a reference: the whole track takes the reference's hemisphere
    track = torch.stack([q[0], -q[0], q[0]])[None]
    out = make_continuous(track, reference=-q[0])
    assert bool(((out[0] * -q[0]).sum(-1) > 0).all())


def test_cholesky_of_a_singular_matrix_retries_with_jitter_and_a_bad_one_is_refused():
    from tacpromp_torch.conditioning import cholesky
    g = torch.Generator().manual_seed(0)
    a = torch.randn(6, 3, generator=g, dtype=torch.float64)
    m = a @ a.T                                              # rank 3 of 6: needs jitter
    assert int(torch.linalg.cholesky_ex(m).info) != 0       # plain Cholesky fails
    chol = cholesky(m)
    assert bool(torch.isfinite(chol).all())
    assert torch.allclose(chol @ chol.T, m, atol=1e-6 * float(m.diagonal().mean()))
    with pytest.raises(ValueError, match="not positive definite"):
        cholesky(-torch.eye(3, dtype=torch.float64), "test matrix")


def test_atre_and_rmse_of_a_batch_are_per_item():
    g = torch.Generator().manual_seed(0)
    desired = torch.randn(2, 3, 4, generator=g, dtype=torch.float64)
    real = torch.randn(2, 3, 4, generator=g, dtype=torch.float64)
    for i in range(2):
        assert float(atre(desired, real)[i]) == pytest.approx(float(atre(desired[i], real[i])))
        assert float(rmse(desired, real)[i]) == pytest.approx(float(rmse(desired[i], real[i])))
    assert float(atre(desired, real)[1]) == pytest.approx(
        float(sum((desired[1, t] - real[1, t]).norm() for t in range(3))))


def test_rotation_helpers_against_scipy():
    from scipy.spatial.transform import Rotation, Slerp
    from tacpromp_torch.orientation import (axis_angle_to_matrix, axis_angle_to_quaternion,
                                            matrix_to_quaternion, matrix_to_rpy, slerp)
    rng = np.random.default_rng(0)
    for _ in range(20):
        axis, angle = rng.normal(size=3), float(rng.uniform(0.05, 3.1))
        rotvec = axis / np.linalg.norm(axis) * angle
        ref = Rotation.from_rotvec(rotvec)
        np.testing.assert_allclose(axis_angle_to_matrix(axis, angle), ref.as_matrix(), atol=1e-12)
        q = axis_angle_to_quaternion(axis, angle)
        np.testing.assert_allclose(abs(q @ np.roll(ref.as_quat(), 1)), 1.0, atol=1e-12)
        np.testing.assert_allclose(matrix_to_rpy(ref.as_matrix()), ref.as_euler("xyz"),
                                   atol=1e-9)
        # every branch of the numpy matrix -> quaternion (trace and the three diagonals)
        m = matrix_to_quaternion(ref.as_matrix())
        np.testing.assert_allclose(abs(m @ np.roll(ref.as_quat(), 1)), 1.0, atol=1e-12)
        assert m[0] >= 0
        other = Rotation.from_rotvec(rng.normal(size=3))
        q0, q1 = np.roll(ref.as_quat(), 1), np.roll(other.as_quat(), 1)
        for s in (0.0, 0.3, 1.0):
            got = slerp(q0, q1, s)
            want = np.roll(Slerp([0, 1], Rotation.concatenate([ref, other]))([s]).as_quat()[0], 1)
            np.testing.assert_allclose(abs(got @ want), 1.0, atol=1e-9)
    for k in range(3):                                     # 180 deg about each axis
        axis = np.eye(3)[k]
        m = matrix_to_quaternion(axis_angle_to_matrix(axis, math.pi))
        np.testing.assert_allclose(np.abs(m), np.r_[0.0, axis], atol=1e-12)
