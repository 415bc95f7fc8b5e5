"""Panda FK/IK of sim.kinematics: the two kinematics backends (pytorch-kinematics, PyBullet)
against each other and PyBullet's own link states, and the one waypoint IK on each."""
import subprocess
import sys

import numpy as np
import pytest
import torch

pb = pytest.importorskip("pybullet")
pytest.importorskip("pytorch_kinematics")

from sim.kinematics import (PandaChain, PyBulletArm, forward_kinematics, inverse_kinematics,
                            joint_limits)
from sim.robot import ARM_HOME, Robot
from tacpromp_torch.orientation import make_continuous, quaternion_to_matrix


@pytest.fixture(scope="module")
def panda():
    import pybullet_data
    torch.set_num_threads(1)
    cid = pb.connect(pb.DIRECT)
    body = pb.loadURDF(f"{pybullet_data.getDataPath()}/franka_panda/panda.urdf",
                       useFixedBase=True, physicsClientId=cid)
    yield cid, body
    pb.disconnect(cid)


@pytest.fixture(scope="module")
def robot():
    """The project's robot (arm + hand) in a bare PyBullet client."""
    from pybullet_utils.bullet_client import BulletClient
    torch.set_num_threads(1)
    p = BulletClient(pb.DIRECT)
    yield Robot.load(p, finger_effort=0.5, thumb_factor=1.0)
    p.disconnect()


def _random_joints(n, seed=0):
    lim = joint_limits().numpy()
    return torch.tensor(np.random.default_rng(seed).uniform(lim[:, 0], lim[:, 1], size=(n, 7)))


def test_backends_agree_on_fk_and_jacobian(robot):
    """PyBullet's flange pose, Jacobian and pose error (of the loaded robot) against
    pytorch-kinematics' (the executor's chain) on random configurations. PyBullet reports link
    states in float32 (7e-8 m at 1 m), so they agree to that, not to 1e-9."""
    Q = _random_joints(64)
    bullet, chain = PyBulletArm(robot), PandaChain()
    assert torch.equal(bullet.limits, chain.limits)
    p_b, R_b = bullet.pose(Q)
    p_c, R_c = chain.pose(Q)
    assert (p_c - p_b).abs().max() < 1.5e-7
    assert (R_c - R_b).abs().max() < 5e-7
    assert (chain.jacobian(Q) - bullet.jacobian(Q)).abs().max() < 1e-7
    # pose error towards the poses of other configurations (rotations up to pi)
    target = forward_kinematics(_random_joints(64, seed=1), continuous=False)
    t_p, t_R = target[:, :3], quaternion_to_matrix(target[:, 3:])
    assert (chain.pose_error(Q, t_p, t_R) - bullet.pose_error(Q, t_p, t_R)).abs().max() < 1e-6
    # pose() leaves the arm at the last configuration asked for, at rest
    for j in robot.arm:
        robot.p.resetJointState(robot.body, j, 0.1, targetVelocity=1.0)
    bullet.pose(Q[-1:])
    states = robot.p.getJointStates(robot.body, robot.arm)
    assert np.allclose([s[0] for s in states], Q[-1].numpy(), atol=1e-12, rtol=0)
    assert all(s[1] == 0.0 for s in states)


@pytest.mark.parametrize("backend", ["pytorch_kinematics", "pybullet"])
def test_ik_reaches_poses_with_each_backend(robot, backend):
    """From the rest posture, poses of random postures near it are reached (checked by the
    backend's own FK), within the joint limits; a path is tracked waypoint by waypoint."""
    kin = PandaChain() if backend == "pytorch_kinematics" else PyBulletArm(robot)
    home = torch.as_tensor(ARM_HOME)
    g = torch.Generator().manual_seed(1)
    lim = joint_limits()
    for _ in range(5):
        q_goal = home + 0.4 * torch.randn(7, generator=g, dtype=home.dtype)
        q_goal = torch.minimum(torch.maximum(q_goal, lim[:, 0] + 0.05), lim[:, 1] - 0.05)
        goal = forward_kinematics(q_goal[None])
        q, err = inverse_kinematics(goal, home, kinematics=kin, return_error=True)
        p, R = kin.pose(q)
        R_goal = quaternion_to_matrix(goal[:, 3:])
        assert (p - goal[:, :3]).norm() < 1e-3 and err[0, 0] < 1e-3 and err[0, 1] < 1e-2
        assert (R - R_goal).abs().max() < 2e-2
        assert ((q >= lim[:, 0]) & (q <= lim[:, 1])).all()
    start = forward_kinematics(home[None])[0]
    path = start.repeat(30, 1)
    path[:, 0] += torch.linspace(0, 0.15, 30)
    path[:, 2] -= torch.linspace(0, 0.2, 30)
    q, err = inverse_kinematics(path, home, kinematics=kin, return_error=True)
    assert err[:, 0].max() < 1e-3 and err[:, 1].max() < 1e-2
    assert (q[1:] - q[:-1]).abs().max() < 0.2                 # one branch, no jumps


def test_ik_pick_first_keeps_the_warm_start_that_reaches():
    """pick="first": the warm start's solution when it reaches the pose (the random starts are
    not solved); an unreachable pose still raises."""
    home = torch.as_tensor(ARM_HOME)
    goal = forward_kinematics((home + 0.2)[None])
    alone = inverse_kinematics(goal, home)
    assert torch.equal(inverse_kinematics(goal, home, restarts=8, pick="first"), alone)
    far = torch.tensor([[1.6, 0.0, 0.5, 1.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    with pytest.raises(ValueError, match="unreachable pose at step 0"):
        inverse_kinematics(far, home, restarts=2, pick="first")
    with pytest.raises(ValueError, match="pick"):
        inverse_kinematics(goal, home, pick="nearest")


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
