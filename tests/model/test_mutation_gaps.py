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
from tacpromp_torch.em import EMSettings, EMState, best_restart, fit_gmm
from tacpromp_torch.metrics import atre, robot_rmse
from tacpromp_torch.orientation import (axis_angle_to_matrix, axis_angle_to_quaternion,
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


def test_resampling_a_stacked_tensor_to_another_length_interpolates_linearly():
    demos = randn(3, 17, 4)
    got = resample(demos, 40)
    assert got.shape == (3, 40, 4)
    grid = np.linspace(0, 16, 40)
    for i in range(3):
        for c in range(4):
            np.testing.assert_allclose(got[i, :, c].numpy(),
                                       np.interp(grid, np.arange(17), demos[i, :, c].numpy()),
                                       rtol=0, atol=1e-12)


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
    x = randn(4, 5, 3)
    singular = x @ x.transpose(-1, -2)                    # rank 3 in 5 dimensions
    batch = torch.cat([singular, torch.eye(5, dtype=torch.float64)[None]])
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
