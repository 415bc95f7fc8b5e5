"""Tests written for the mutants that survived mutation testing of the model layer
(``scripts/mutation_test.sh``): each checks a behaviour against an independent reference
(closed form, numpy, scipy) or a stated property."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from tacpromp_torch.basis import gaussian_basis, phase, resample
from tacpromp_torch.conditioning import ObservationModel, cholesky, innovation_cholesky
from tacpromp_torch.em import (EMSettings, EMState, best_restart, e_step, fit_gmm, kmeans,
                               kmeans_plusplus, unchanged)
from tacpromp_torch.metrics import atre, robot_rmse
from tacpromp_torch.orientation import (axis_angle_to_matrix, axis_angle_to_quaternion,
                                        make_continuous, make_sign_consistent,
                                        matrix_to_quaternion, matrix_to_rotation_vector,
                                        matrix_to_rpy, quaternion_to_matrix, slerp)
from tacpromp_torch.scaling import fit_minmax

G = torch.Generator().manual_seed(11)


def randn(*shape):
    return torch.randn(*shape, generator=G, dtype=torch.float64)


# ---- metrics ---------------------------------------------------------------------------------
def test_atre_of_a_trajectory_is_the_sum_of_its_step_distances():
    desired, real = randn(6, 15), randn(6, 15)
    dist = np.linalg.norm(desired.numpy() - real.numpy(), axis=-1)
    got = atre(desired, real)
    assert got.shape == ()
    assert float(got) == pytest.approx(dist.sum(), rel=1e-12)
    assert float(atre(desired, real, squared=True)) == pytest.approx((dist ** 2).sum(), rel=1e-12)
    assert float(atre(desired[2], real[2])) == pytest.approx(dist[2], rel=1e-12)   # one step
    assert atre(desired[None].expand(3, -1, -1), real[None].expand(3, -1, -1)).shape == (3,)


def _unit(q):
    return q / q.norm(dim=-1, keepdim=True)


def test_robot_rmse_reads_the_groups_of_the_layout_given():
    layout = {"arm": 7, "tactile": 3, "hand": 2}
    d, r = randn(10, 12), randn(10, 12)
    d[:, 3:7], r[:, 3:7] = _unit(d[:, 3:7]), _unit(r[:, 3:7])
    got = robot_rmse(d, r, layout)
    want_hand = math.sqrt(float(((d[:, 10:12] - r[:, 10:12]) ** 2).sum(-1).mean()))
    want_pos = math.sqrt(float(((d[:, :3] - r[:, :3]) ** 2).sum(-1).mean()))
    assert float(got["hand"]) == pytest.approx(want_hand, rel=1e-12)
    assert float(got["arm_position"]) == pytest.approx(want_pos, rel=1e-12)


def test_robot_rmse_of_a_batch_is_that_of_each_trajectory():
    b, t = 3, 20
    desired, real = randn(b, t, 27), randn(b, t, 27)
    desired[..., 23:27], real[..., 23:27] = _unit(desired[..., 23:27]), _unit(real[..., 23:27])
    got = robot_rmse(desired, real)
    for i in range(b):
        d, r = desired[i].numpy(), real[i].numpy()
        rms = lambda e: math.sqrt(float(np.mean(e ** 2)))              # noqa: E731
        qd, qr = d[:, 23:27], r[:, 23:27]
        eucl = np.minimum(np.linalg.norm(qd - qr, axis=-1), np.linalg.norm(qd + qr, axis=-1))
        geo = 2 * np.arccos(np.clip(np.abs((qd * qr).sum(-1)), 0, 1))
        want = {"hand": rms(np.linalg.norm(d[:, 15:20] - r[:, 15:20], axis=-1)),
                "arm_position": rms(np.linalg.norm(d[:, 20:23] - r[:, 20:23], axis=-1)),
                "arm_orientation": rms(eucl), "arm_orientation_geodesic": rms(geo)}
        for key, value in want.items():
            assert got[key].shape == (b,)
            assert float(got[key][i]) == pytest.approx(value, rel=1e-10), key


# ---- scaling and basis -----------------------------------------------------------------------
@pytest.mark.parametrize("value_range", [(-1.0, 1.0), (2.0, 5.0)])
def test_minmax_maps_the_scaled_channels_onto_any_range(value_range):
    a, b = value_range
    traj = randn(4, 30, 5) * 3 + 1
    traj[..., 3] = 7.0                                     # constant channel: spans 1, shifted to a
    offset, scale = fit_minmax(traj, [0, 2, 3], value_range=value_range)
    x = traj.numpy()
    for c in (0, 2):
        lo, hi = x[..., c].min(), x[..., c].max()
        want = a + (b - a) * (x[..., c] - lo) / (hi - lo)
        np.testing.assert_allclose(((traj[..., c] - offset[c]) / scale[c]).numpy(), want,
                                   rtol=0, atol=1e-12)
    np.testing.assert_allclose(((traj[..., 3] - offset[3]) / scale[3]).numpy(), a, atol=1e-12)
    assert float(scale[3]) == pytest.approx(1.0 / (b - a))
    for c in (1, 4):                                       # raw units
        assert float(offset[c]) == 0.0 and float(scale[c]) == 1.0


@pytest.mark.parametrize("width", [0.0, -0.1])
def test_gaussian_basis_refuses_a_width_that_is_not_positive(width):
    with pytest.raises(ValueError, match="basis width must be positive"):
        gaussian_basis(phase(10), 5, width)


@pytest.mark.parametrize("as_list", [False, True])
@pytest.mark.parametrize("channels", [4, 40])          # 40: as many channels as output steps
def test_resampling_to_another_length_interpolates_linearly(as_list, channels):
    demos = randn(3, 17, channels)
    got = resample(list(demos) if as_list else demos, 40)
    assert got.shape == (3, 40, channels)
    grid = np.linspace(0, 16, 40)
    for i in range(3):
        for c in range(0, channels, 7):
            np.testing.assert_allclose(got[i, :, c].numpy(),
                                       np.interp(grid, np.arange(17), demos[i, :, c].numpy()),
                                       rtol=0, atol=1e-12)


def test_one_basis_function_and_the_default_width():
    z = phase(11)
    np.testing.assert_allclose(gaussian_basis(z, 1).numpy(), 1.0, atol=1e-15)
    with pytest.raises(ValueError, match="num_basis must be >= 1"):
        gaussian_basis(z, 0)
    for k in (2, 5):      # default width: the spacing 1 / (K - 1) of the centres
        c = np.linspace(0, 1, k)
        g = np.exp(-0.5 * ((z.numpy()[:, None] - c[None]) * (k - 1)) ** 2)
        np.testing.assert_allclose(gaussian_basis(z, k).numpy(), g / g.sum(1, keepdims=True),
                                   rtol=0, atol=1e-14)


# ---- orientation -----------------------------------------------------------------------------
def test_quaternion_matrix_conversions_with_two_batch_dimensions_match_scipy():
    rot = Rotation.random(12, random_state=5)
    q = torch.from_numpy(rot.as_quat()[:, [3, 0, 1, 2]]).reshape(3, 4, 4)   # (w, x, y, z)
    mats = torch.from_numpy(rot.as_matrix()).reshape(3, 4, 3, 3)
    np.testing.assert_allclose(quaternion_to_matrix(q).numpy(), mats.numpy(), atol=1e-12)
    back = matrix_to_quaternion(mats)
    want = np.where(q[..., :1].numpy() < 0, -q.numpy(), q.numpy())
    np.testing.assert_allclose(back.numpy(), want, atol=1e-12)
    np.testing.assert_allclose(back.norm(dim=-1).numpy(), 1.0, atol=1e-12)


def test_rotation_vector_of_a_tiny_rotation_is_axis_times_angle():
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    for angle in (3e-7, 0.4, 2.5):
        v = matrix_to_rotation_vector(axis_angle_to_matrix(axis, angle))
        np.testing.assert_allclose(v, axis * angle, rtol=1e-6, atol=1e-15)


@pytest.mark.parametrize("pitch", [math.pi / 2, -math.pi / 2])
def test_rpy_at_gimbal_lock_rebuilds_the_rotation(pitch):
    """At pitch +-90 deg roll and yaw share an axis: the returned angles (roll 0) must still give
    back the same matrix R = Rz(yaw) Ry(pitch) Rx(roll)."""
    R = Rotation.from_euler("xyz", [0.7, pitch, -0.4]).as_matrix()
    r, p, y = matrix_to_rpy(R)
    assert r == 0.0 and p == pytest.approx(pitch, abs=1e-6)
    np.testing.assert_allclose(Rotation.from_euler("xyz", [r, p, y]).as_matrix(), R, atol=1e-7)


def test_conversions_return_numpy_for_numpy_and_full_precision():
    R = axis_angle_to_matrix([0.0, 0.0, 1.0], 0.3)
    assert isinstance(matrix_to_rotation_vector(R), np.ndarray)
    q = axis_angle_to_quaternion(torch.tensor([0.0, 0.0, 2.0], dtype=torch.float64), 0.3)
    assert q.dtype == torch.float64
    assert float(q[0]) == math.cos(0.15) and float(q[3]) == math.sin(0.15)


def test_sign_continuity_of_single_and_batched_tracks():
    """Against a plain loop: each step takes the sign closer to the previous step's quaternion;
    with a reference each track then takes the sign that puts its end in the reference's
    hemisphere."""
    rot = Rotation.from_rotvec(np.linspace(0, 1, 12)[:, None] * np.array([0.3, 1.0, -0.5]))
    base = torch.from_numpy(rot.as_quat()[:, [3, 0, 1, 2]])
    flips = torch.tensor([1, -1, -1, 1, -1, 1, 1, -1, 1, 1, -1, -1], dtype=torch.float64)

    def loop(q, ref=None):
        out = [q[0]]
        for t in range(1, len(q)):
            out.append(q[t] if float(q[t] @ out[-1]) >= 0 else -q[t])
        out = torch.stack(out)
        if ref is not None and float(out[-1] @ ref) < 0:
            out = -out
        return out

    track = base * flips[:, None]
    assert torch.equal(make_continuous(track), loop(track))
    batch = torch.stack([track, -track, track.flip(0)]).reshape(3, 1, 12, 4).expand(3, 2, 12, 4)
    ref = -base[-1]
    got = make_continuous(batch, reference=ref)
    for i in range(3):
        for j in range(2):
            assert torch.equal(got[i, j], loop(batch[i, j], ref))
    # make_sign_consistent with a reference flips whole demos, keeping unit quaternions
    aligned, finals = make_sign_consistent(torch.stack([base, -base]), reference=base[-1:])
    assert torch.equal(aligned[1], base) and torch.equal(finals[1], base[-1])


def test_slerp_of_nearly_equal_quaternions_follows_the_arc():
    axis = np.array([1.0, 2.0, -1.0])
    q0 = np.array([1.0, 0.0, 0.0, 0.0])
    q1 = axis_angle_to_quaternion(axis, 1e-3)
    for s in (0.0, 0.3, 1.0):
        got = slerp(q0, q1, s)
        np.testing.assert_allclose(got, axis_angle_to_quaternion(axis, s * 1e-3), atol=1e-12)
        assert np.linalg.norm(got) == pytest.approx(1.0, abs=1e-14)


# ---- EM ----------------------------------------------------------------------------------------
def test_an_empty_component_is_reseeded_at_the_worst_explained_demo():
    """Start with component 2 owning nothing: the first iteration gives it the statistics of the
    demo the mixture explains worst, the far outlier, so its mean is that demo."""
    z = torch.cat([randn(10, 2) * 0.3 + torch.tensor([5.0, 5.0], dtype=torch.float64),
                   randn(10, 2) * 0.3 + torch.tensor([-5.0, 5.0], dtype=torch.float64),
                   torch.tensor([[0.0, -30.0]], dtype=torch.float64)])
    labels = torch.tensor([0] * 10 + [1] * 10 + [0])
    init = torch.nn.functional.one_hot(labels, 3).to(torch.float64)
    gmm = fit_gmm(z[None], None, 3, cov_model="full", max_iter=1, tol=0.0, init_resp=init[None])
    assert gmm.n_iter == 1
    assert torch.equal(gmm.means[0, 2], z[-1])
    np.testing.assert_allclose(gmm.means[0, 1].numpy(), z[10:20].mean(0).numpy(), atol=1e-12)


def test_kmeans_plusplus_never_seeds_on_a_masked_demo_even_where_points_coincide():
    z = torch.zeros(2, 7, 2, dtype=torch.float64)
    z[0, :6] = 1.0                                    # fit 0: six coinciding demos ...
    z[0, 6] = 50.0                                    # ... and a far one that is masked out
    z[1] = randn(7, 2)
    z[1, 6] = 80.0                                    # fit 1: a far masked demo too
    mask = torch.ones(2, 7)
    mask[:, 6] = 0
    for u in (torch.zeros(2, 3, dtype=torch.float64), torch.full((2, 3), 0.999,
                                                                  dtype=torch.float64)):
        centres = kmeans_plusplus(z, mask, 3, u)
        assert torch.equal(centres[0], torch.ones(3, 2, dtype=torch.float64))
        assert float(centres[1].abs().max()) < 50


def test_lloyd_iterations_move_the_centres_to_the_cluster_means():
    z = torch.tensor([[[10.0], [10.5], [11.0], [12.0], [12.5], [13.0]]], dtype=torch.float64)
    labels = kmeans(z, torch.ones(1, 6), torch.tensor([[[9.0], [14.0]]], dtype=torch.float64))
    assert labels[0].tolist() == [0, 0, 0, 1, 1, 1]


def test_unchanged_means_equal_to_a_thousand_ulp():
    x = randn(3, 4)
    eps = torch.finfo(torch.float64).eps
    assert unchanged(x, x).all()
    assert unchanged(x * (1 + 10 * eps), x).all()
    moved = x.clone()
    moved[1, 2] += 1e-9
    assert unchanged(moved, x).tolist() == [True, False, True]


def test_final_log_likelihood_of_many_fits_that_ran_out_of_iterations():
    """More fits than one E-step chunk, none at a fixed point (tol=0): every fit's final mean
    log-likelihood is that of its own final parameters (to rounding: the returned covariances
    are symmetrised after that E-step)."""
    z = randn(40, 12, 2)
    gmm = fit_gmm(z, None, 2, n_init=1, max_iter=2, tol=0.0, cov_model="full")
    _, loglik = e_step(z, torch.ones(40, 12, dtype=torch.float64), gmm)
    np.testing.assert_allclose(gmm.log_likelihood.numpy(), loglik.mean(-1).numpy(), rtol=1e-9)


def test_unknown_covariance_model_is_named():
    with pytest.raises(ValueError, match="unknown covariance model 'diag'"):
        EMSettings(2, "diag")


def test_zero_statistics_have_the_shapes_of_the_active_fits():
    state = EMState(EMSettings(3)).start(randn(2, 9, 4), n_init=2)
    zero, stats = state.zero_statistics(), state.statistics()
    for a, b in zip(zero.fields(), stats.fields()):
        assert a.shape == b.shape and a.dtype == b.dtype and not a.any()


def test_best_restart_is_the_first_within_a_relative_1e9_of_the_best():
    ll = torch.tensor([[-1000.0 - 1e-7, -1000.0, -1001.0],     # within 1e-9 * 1001: the first
                       [-1000.0 - 1e-5, -1000.0, -1001.0],     # outside: the maximum
                       [-3.0, -2.0, -2.0]], dtype=torch.float64)
    assert best_restart(ll).tolist() == [0, 1, 1]


def test_statistics_without_second_moments_cannot_be_summed():
    state = EMState(EMSettings(2)).start(randn(1, 8, 3))
    stats = state.statistics(full=False)
    with pytest.raises(ValueError, match="cannot be summed"):
        stats + stats


# ---- conditioning ------------------------------------------------------------------------------
def test_cholesky_of_a_batch_adds_jitter_only_as_needed_and_names_a_failure():
    x = randn(2, 5, 3)
    singular = x @ x.transpose(-1, -2)                    # rank 3 in 5 dimensions
    batch = torch.cat([1e8 * singular[:1], singular[1:], torch.eye(5, dtype=torch.float64)[None]])
    chol = cholesky(batch)
    rebuilt = chol @ chol.transpose(-1, -2)
    scale = batch.diagonal(dim1=-2, dim2=-1).abs().mean(-1)[:, None, None]
    assert float(((rebuilt - batch).abs() / scale).max()) < 1e-6
    assert torch.equal(torch.tril(chol), chol)
    with pytest.raises(ValueError, match="the test matrix is not positive definite"):
        cholesky(-batch, "test matrix")


def test_a_negative_innovation_covariance_is_named_in_the_error():
    obs = ObservationModel(torch.ones(1, 3, dtype=torch.float64), torch.tensor([0]),
                           torch.tensor([1e-6], dtype=torch.float64), 1)
    hu = torch.ones(1, 1, dtype=torch.float64)
    with pytest.raises(ValueError, match="innovation covariance"):
        innovation_cholesky(hu, -10.0 * hu, 0.0, obs)
