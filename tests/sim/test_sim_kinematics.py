"""Panda FK/IK of sim.kinematics against PyBullet's own link states."""
import subprocess
import sys

import numpy as np
import pytest
import torch

pb = pytest.importorskip("pybullet")
pytest.importorskip("pytorch_kinematics")

from sim.kinematics import forward_kinematics, inverse_kinematics, joint_limits
from tacpromp_torch.orientation import make_continuous


@pytest.fixture(scope="module")
def panda():
    import pybullet_data
    torch.set_num_threads(1)
    cid = pb.connect(pb.DIRECT)
    body = pb.loadURDF(f"{pybullet_data.getDataPath()}/franka_panda/panda.urdf",
                       useFixedBase=True, physicsClientId=cid)
    yield cid, body
    pb.disconnect(cid)


def _pybullet_pose(cid, body, q):
    for j, v in enumerate(q):
        pb.resetJointState(body, j, float(v), physicsClientId=cid)
    s = pb.getLinkState(body, 7, computeForwardKinematics=True, physicsClientId=cid)  # link8
    x, y, z, w = s[5]
    return np.array([*s[4], w, x, y, z])


def test_fk_matches_pybullet_link_states(panda):
    cid, body = panda
    lim = joint_limits().numpy()
    Q = np.random.default_rng(0).uniform(lim[:, 0], lim[:, 1], size=(64, 7))
    ref = np.array([_pybullet_pose(cid, body, q) for q in Q])
    got = forward_kinematics(torch.tensor(Q), continuous=False).numpy()
    assert np.abs(got[:, :3] - ref[:, :3]).max() < 1e-6
    sign = np.sign((got[:, 3:] * ref[:, 3:]).sum(1, keepdims=True))
    assert np.abs(got[:, 3:] - sign * ref[:, 3:]).max() < 1e-6
    assert np.allclose(np.linalg.norm(got[:, 3:], axis=1), 1.0)


def test_fk_is_batched_and_continuous():
    q = torch.zeros(3, 50, 7, dtype=torch.float64)
    q[..., 6] = torch.linspace(-2.9, 2.9, 50)          # a full turn of the last joint
    pose = forward_kinematics(q)
    assert pose.shape == (3, 50, 7)
    dots = (pose[:, 1:, 3:] * pose[:, :-1, 3:]).sum(-1)
    assert (dots > 0).all()


def test_make_continuous_flips_signs():
    q = torch.tensor([[1.0, 0, 0, 0], [-1.0, 0, 0, 0], [0.99, 0.1, 0, 0]])
    out = make_continuous(q)
    assert (out[:, 0] > 0).all()


def test_ik_tracks_a_path_within_joint_limits():
    q0 = torch.tensor([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785], dtype=torch.float64)
    start = forward_kinematics(q0[None])[0]
    path = start.repeat(60, 1)
    path[:, 0] += torch.linspace(0, 0.15, 60)
    path[:, 2] -= torch.linspace(0, 0.2, 60)
    q = inverse_kinematics(path, q0)
    err = (forward_kinematics(q)[:, :3] - path[:, :3]).norm(dim=-1)
    assert err.max() < 1e-3
    lim = joint_limits()
    assert ((q >= lim[:, 0]) & (q <= lim[:, 1])).all()


def test_ik_unreachable_pose_raises_value_error():
    q0 = torch.tensor([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785], dtype=torch.float64)
    far = torch.tensor([1.6, 0.0, 0.5, 1.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    with pytest.raises(ValueError, match="unreachable pose at step 0"):
        inverse_kinematics(far, q0, restarts=2)


def test_ik_best_effort_reports_each_waypoints_true_miss():
    """on_miss="nearest" goes on past unreachable waypoints; the misses it reports are the
    pose errors of its joints (checked by FK here), reachable waypoints are still met, and
    nothing leaves the joint limits."""
    q0 = torch.tensor([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785], dtype=torch.float64)
    start = forward_kinematics(q0[None])[0]
    path = start.repeat(40, 1)
    path[:, 0] += torch.cat([torch.linspace(0, 0.1, 20), torch.linspace(0.1, 1.2, 10),
                             torch.linspace(0.1, 0.0, 10)])       # steps 20-29 out of reach
    with pytest.raises(ValueError, match="unreachable pose at step 2"):
        inverse_kinematics(path, q0, retries=4)
    q, err = inverse_kinematics(path, q0, retries=4, on_miss="nearest", return_error=True)
    got = forward_kinematics(q)
    e_pos = (got[:, :3] - path[:, :3]).norm(dim=-1)
    dot = (got[:, 3:] * path[:, 3:]).sum(-1).abs().clamp(max=1.0)
    e_rot = 2 * torch.acos(dot)
    assert torch.allclose(err[:, 0], e_pos, atol=1e-9)
    assert torch.allclose(err[:, 1], e_rot, atol=1e-5)
    assert (err[23:30, 0] > 0.1).all()                  # 0.47-1.1 m beyond the start
    reach = torch.ones(40, dtype=torch.bool)
    reach[20:35] = False                                  # back on the path within 5 waypoints
    assert err[reach, 0].max() < 1e-3 and err[reach, 1].max() < 1e-2
    lim = joint_limits()
    assert ((q >= lim[:, 0]) & (q <= lim[:, 1])).all()
    qs, es = inverse_kinematics(path, q0, on_miss="stop", return_error=True)
    first = int(torch.isinf(es[:, 0]).nonzero()[0])
    assert 20 <= first <= 23 and torch.isinf(es[first:]).all()
    assert torch.equal(qs[:first], inverse_kinematics(path[:first], q0))
    assert (qs[first:] == qs[first - 1]).all()
    with pytest.raises(ValueError, match="on_miss"):
        inverse_kinematics(path, q0, on_miss="skip")


def test_core_package_imports_without_pytorch_kinematics():
    code = ("import sys, tacpromp_torch; "
            "assert 'pytorch_kinematics' not in sys.modules, 'imported pytorch_kinematics'")
    subprocess.run([sys.executable, "-c", code], check=True)
