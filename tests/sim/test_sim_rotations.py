"""tacpromp_torch.orientation, the one rotation module: against pytorch-kinematics' conversions
(an independent implementation) and numpy against torch."""
import numpy as np
import pytest
import torch

from tacpromp_torch import orientation as rot

pk = pytest.importorskip("pytorch_kinematics")


def _random_quaternions(n=200, seed=0):
    q = torch.randn(n, 4, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    return q / q.norm(dim=-1, keepdim=True)


def test_conversions_match_pytorch_kinematics():
    q = _random_quaternions()
    R = rot.quaternion_to_matrix(q)
    assert torch.equal(R, pk.quaternion_to_matrix(q / q.norm(dim=-1, keepdim=True)))
    back = rot.matrix_to_quaternion(R)
    assert (back[:, 0] >= 0).all()
    assert torch.allclose(back, q * torch.sign(q[:, :1]), atol=1e-12)
    v = rot.matrix_to_rotation_vector(R)
    ref = pk.matrix_to_axis_angle(R)
    angle = ref.norm(dim=-1, keepdim=True)
    ref = torch.where(angle > torch.pi, ref * (1 - 2 * torch.pi / angle), ref)
    assert torch.allclose(v, ref, atol=1e-12) and (v.norm(dim=-1) <= torch.pi + 1e-12).all()


def test_numpy_and_torch_inputs_agree():
    q = _random_quaternions(20)
    for k in range(20):
        R_np = rot.quaternion_to_matrix(q[k].numpy())
        assert isinstance(R_np, np.ndarray)
        np.testing.assert_allclose(R_np, rot.quaternion_to_matrix(q[k]).numpy(), atol=1e-12)
        np.testing.assert_allclose(rot.matrix_to_quaternion(R_np),
                                   rot.matrix_to_quaternion(torch.as_tensor(R_np)).numpy(),
                                   atol=1e-12)
    axis, angle = np.array([0.3, -1.0, 0.5]), 0.7
    R = rot.axis_angle_to_matrix(axis, angle)
    q_aa = rot.axis_angle_to_quaternion(torch.as_tensor(axis), angle)
    np.testing.assert_allclose(rot.quaternion_to_matrix(q_aa).numpy(), R, atol=1e-12)
    np.testing.assert_allclose(rot.matrix_to_rotation_vector(R),
                               angle * axis / np.linalg.norm(axis), atol=1e-12)
    xyzw = rot.wxyz_to_xyzw(q.numpy())
    assert np.array_equal(rot.xyzw_to_wxyz(xyzw), q.numpy())
    assert torch.equal(rot.xyzw_to_wxyz(rot.wxyz_to_xyzw(q)), q)


def test_urdf_rpy_reproduces_the_matrix():
    R = rot.axis_angle_to_matrix([0.2, 0.5, -0.4], 1.1)
    r, p, y = rot.matrix_to_rpy(R)
    Rx = rot.axis_angle_to_matrix([1, 0, 0], r)
    Ry = rot.axis_angle_to_matrix([0, 1, 0], p)
    Rz = rot.axis_angle_to_matrix([0, 0, 1], y)
    np.testing.assert_allclose(Rz @ Ry @ Rx, R, atol=1e-12)


def test_make_continuous_numpy_torch_and_reference():
    q = _random_quaternions(1)[0]
    track = torch.stack([q, -q, q, -q * 0.999 + 0.001])
    out = rot.make_continuous(track)
    assert torch.equal(out[0], q) and ((out[1:] * out[:-1]).sum(-1) > 0).all()
    np.testing.assert_array_equal(rot.make_continuous(track.numpy()), out.numpy())
    flipped = rot.make_continuous(track.numpy(), reference=-q.numpy())
    np.testing.assert_array_equal(flipped, -out.numpy())
    batch = rot.make_continuous(torch.stack([track, -track]))
    assert torch.equal(batch[0], out) and torch.equal(batch[1], -out)


def test_slerp_ends_and_midpoint():
    a = rot.axis_angle_to_quaternion(torch.tensor([0.0, 0.0, 1.0]), 0.0).numpy()
    b = rot.axis_angle_to_quaternion(torch.tensor([0.0, 0.0, 1.0]), 1.0).numpy()
    np.testing.assert_allclose(rot.slerp(a, b, 0.0), a, atol=1e-12)
    np.testing.assert_allclose(rot.slerp(a, -b, 1.0), b, atol=1e-12)     # the shorter way
    mid = rot.axis_angle_to_quaternion(torch.tensor([0.0, 0.0, 1.0]), 0.5).numpy()
    np.testing.assert_allclose(rot.slerp(a, b, 0.5), mid, atol=1e-12)
