"""The object-frame arm option: exact frame transforms, and a grasp that moves rigidly with the
object reproduced at held-out placements, inside and outside the training range."""
from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch

from tacpromp_torch import TacProMPMixture
from tacpromp_torch import frames
from tacpromp_torch.orientation import quaternion_to_matrix

from small_data import SMALL, SMALL_NOISE

# placements outside the training range are extrapolations by design: the warning is expected
pytestmark = pytest.mark.filterwarnings("ignore::tacpromp_torch.ExtrapolationWarning")
T = 50
NOISE = dict(SMALL_NOISE, arm=1e-6)      # the robot's measured state: 1 mm, not the 1 cm default
NOMINAL = torch.tensor([0.55, 0.05, 0.0], dtype=torch.float64)
GRASP = torch.tensor([-0.06, 0.02, 0.12], dtype=torch.float64)      # in the object frame
PRE = torch.tensor([-0.12, 0.02, 0.18], dtype=torch.float64)
Q_GRASP = torch.tensor([0.0, 1.0, 0.0, 0.0], dtype=torch.float64)  # pointing down


def _qz(a):
    return torch.stack([torch.cos(a / 2), 0 * a, 0 * a, torch.sin(a / 2)], -1)


def _rz(a, v):
    c, s = math.cos(a), math.sin(a)
    return torch.stack([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])


def rigid_demos(poses, seed=0):
    """Demos (N, T, 12) of the SMALL layout grasping an object at planar ``poses`` (N, 3): a
    transit from a random start to a pre-grasp, a straight approach, the hand closing and the
    touch rising; pre-grasp, grasp and grasp orientation are fixed in the object frame."""
    g = torch.Generator().manual_seed(seed)
    s = torch.linspace(0, 1, T, dtype=torch.float64)
    out = []
    for x, y, yaw in poses.tolist():
        o = torch.tensor([x, y, 0.0], dtype=torch.float64)
        start = torch.tensor([0.35, -0.1, 0.45], dtype=torch.float64) + \
            0.04 * torch.randn(3, generator=g, dtype=torch.float64)
        q0 = torch.tensor([0.2, 0.95, 0.1, 0.0], dtype=torch.float64) + \
            0.05 * torch.randn(4, generator=g, dtype=torch.float64)
        q0 = q0 / q0.norm()
        pre = o + _rz(yaw, PRE)
        grasp = o + _rz(yaw, GRASP)
        qg = frames.quat_multiply(_qz(torch.tensor(yaw, dtype=torch.float64)), Q_GRASP)
        if float((q0 * qg).sum()) < 0:
            q0 = -q0
        u = (s / 0.4).clamp(0, 1)
        u = u * u * (3 - 2 * u)
        v = ((s - 0.4) / 0.3).clamp(0, 1)
        pos = start + u[:, None] * (pre - start) + v[:, None] * (grasp - pre)
        quat = q0 + u[:, None] * (qg - q0)
        quat = quat / quat.norm(dim=-1, keepdim=True)
        close = ((s - 0.7) / 0.2).clamp(0, 1)
        amp = 1.0 + 0.1 * torch.randn(1, generator=g, dtype=torch.float64)
        tactile = 800 * amp * close[:, None] * torch.tensor([1.0, 0.6, 0.3], dtype=torch.float64)
        hand = close[:, None] * torch.tensor([1.2, 0.8], dtype=torch.float64)
        out.append(torch.cat([tactile, hand, pos, quat], -1))
    return torch.stack(out)


def placements(n, lo, hi, seed):
    """Planar offsets from NOMINAL with |dx|, |dy| in [lo, hi] m and yaw in [-20, 20] deg
    scaled likewise."""
    g = torch.Generator().manual_seed(seed)
    mag = lo + (hi - lo) * torch.rand(n, 2, generator=g, dtype=torch.float64)
    sign = torch.where(torch.rand(n, 2, generator=g) < 0.5, -1.0, 1.0).to(torch.float64)
    yaw = (2 * torch.rand(n, generator=g, dtype=torch.float64) - 1) * math.radians(20) * hi / 0.05
    return NOMINAL + torch.cat([mag * sign, yaw[:, None]], -1)


def test_frame_transform_round_trip_and_jacobian():
    g = torch.Generator().manual_seed(0)
    pose7 = torch.randn(5, 7, generator=g, dtype=torch.float64)
    pose7[:, 3:] /= pose7[:, 3:].norm(dim=-1, keepdim=True)
    frame = torch.randn(5, 3, generator=g, dtype=torch.float64)
    alpha = torch.rand(5, generator=g, dtype=torch.float64)
    rel = frames.to_frame(pose7, frame, alpha)
    torch.testing.assert_close(frames.from_frame(rel, frame, alpha), pose7, atol=1e-15, rtol=0)
    # anchored at a start point: exact too, and at alpha = 0 the position is p - start
    start = torch.randn(5, 3, generator=g, dtype=torch.float64)
    f6 = torch.cat([frame, start], -1)
    rel6 = frames.to_frame(pose7, f6, alpha)
    torch.testing.assert_close(frames.from_frame(rel6, f6, alpha), pose7, atol=1e-15, rtol=0)
    zero = torch.zeros(5, dtype=torch.float64)
    torch.testing.assert_close(frames.to_frame(pose7, f6, zero)[:, :3], pose7[:, :3] - start)
    torch.testing.assert_close(frames.to_frame(pose7, f6, torch.ones(5, dtype=torch.float64)),
                               frames.to_frame(pose7, frame, torch.ones(5, dtype=torch.float64)))
    # alpha = 1: the object frame, checked with rotation matrices
    rel1 = frames.to_frame(pose7, frame, torch.ones(5, dtype=torch.float64))
    for i in range(5):
        c, s = math.cos(frame[i, 2]), math.sin(frame[i, 2])
        rz = torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=torch.float64)
        p = pose7[i, :3] - torch.cat([frame[i, :2], torch.zeros(1, dtype=torch.float64)])
        torch.testing.assert_close(rel1[i, :3], rz.T @ p)
        torch.testing.assert_close(quaternion_to_matrix(rel1[i, 3:]),
                                   rz.T @ quaternion_to_matrix(pose7[i, 3:]))
    # alpha = 0: the world frame
    torch.testing.assert_close(frames.to_frame(pose7, frame, torch.zeros(5, dtype=torch.float64)),
                               pose7, atol=0, rtol=0)
    # the Jacobian of from_frame with respect to the relative pose
    for i in range(2):
        jac = torch.autograd.functional.jacobian(
            lambda x: frames.from_frame(x, frame[i], alpha[i]), rel[i])
        torch.testing.assert_close(frames.frame_jacobian(alpha[i] * frame[i, 2]), jac)
    a = frames.ramp(torch.linspace(0, 1, 11, dtype=torch.float64), 0.0, 0.4)
    assert float(a[0]) == 0 and float(a[4]) == 1 and bool((a.diff() >= 0).all())


def _fit(frame, poses, demos, **kw):
    model = TacProMPMixture(1, SMALL, NOISE, num_basis=15, num_steps=T, seed=0,
                            context={"object": 3},
                            context_noise={"object": [1e-6, 1e-6, 7.6e-5]}, arm_frame=frame, **kw)
    return model.fit(demos, context={"object": poses})


def test_start_object_frame_starts_where_observed_without_a_start_regression(trained):
    """arm_frame="start_object": the start position is a frame, not evidence: observing it
    moves the start exactly there and leaves the grasp (fixed in the object frame) alone."""
    model = trained["start_object"]
    poses = placements(3, 0.0, 0.04, seed=21)
    test = rigid_demos(poses, seed=22)
    far = test[:, 0, 5:].clone()
    far[:, :3] += torch.tensor([0.2, -0.15, 0.1], dtype=torch.float64)   # far from every demo
    post = model.condition({"tactile": test[:, -1, :3], "arm": far},
                           at={"tactile": -1, "arm": 0}, context={"object": poses})
    # exactly there but for the basis fit of a path that starts at 0 (< 1 mm)
    torch.testing.assert_close(post.mean[:, 0, 5:8], far[:, :3], atol=1e-3, rtol=0)
    assert float((post.mean[:, -1, 5:8] - test[:, -1, 5:8]).norm(dim=-1).max()) < 2e-3
    # without the start, the demos' mean start
    mean_start = model.condition({"tactile": test[:, -1, :3]}, context={"object": poses})
    torch.testing.assert_close(mean_start.mean[:, 0, 5:8],
                               model.start_mean.expand(3, 3), atol=2e-3, rtol=0)


@pytest.fixture(scope="module")
def trained():
    poses = placements(30, 0.0, 0.05, seed=1)
    demos = rigid_demos(poses, seed=2)
    return {f: _fit(f, poses, demos) for f in ("world", "object", "start_object")}


def _grasp_errors(model, n, lo, hi, seed):
    poses = placements(n, lo, hi, seed)
    test = rigid_demos(poses, seed=seed + 100)
    post = model.condition({"tactile": test[:, -1, :3], "arm": test[:, 0, 5:]},
                           at={"tactile": -1, "arm": 0}, context={"object": poses})
    pos_err = (post.mean[:, -1, 5:8] - test[:, -1, 5:8]).norm(dim=-1)
    start_err = (post.mean[:, 0, 5:8] - test[:, 0, 5:8]).norm(dim=-1)
    return pos_err, start_err


def test_object_frame_reproduces_moved_grasps_and_extrapolates(trained):
    inside = {f: _grasp_errors(m, 10, 0.0, 0.05, seed=7) for f, m in trained.items()}
    outside = {f: _grasp_errors(m, 10, 0.06, 0.10, seed=8) for f, m in trained.items()}
    # the grasp moves rigidly with the object: the object frame reproduces it to < 2 mm at
    # held-out placements, in the training range and 6-10 cm off nominal (twice the range)
    for f in ("object", "start_object"):
        assert float(inside[f][0].max()) < 2e-3
        assert float(outside[f][0].max()) < 2e-3
        # far better than the world-frame model with the same context, most of all outside
        assert float(inside[f][0].mean()) < 0.5 * float(inside["world"][0].mean())
        assert float(outside[f][0].mean()) < 0.2 * float(outside["world"][0].mean())
    # anchored at the observed start, the start is exact up to the basis fit (< 1 mm)
    assert float(inside["start_object"][1].max()) < 1e-3
    # both start where the robot is (measured with 1 mm noise)
    for f in trained:
        assert float(inside[f][1].max()) < 5e-3


def test_object_frame_variance_and_samples_agree(trained):
    model = trained["object"]
    poses = placements(1, 0.02, 0.04, seed=9)
    test = rigid_demos(poses, seed=11)
    post = model.condition({"tactile": test[0, -1, :3]}, at={"tactile": -1},
                           context={"object": poses[0]})
    draws = post.sample(4000, generator=torch.Generator().manual_seed(0))
    emp = draws[..., 5:8].var(0)
    ref = post.variance[..., 5:8]
    big = ref > ref.max() * 1e-2
    ratio = emp[big] / ref[big]
    assert float((ratio - 1).abs().max()) < 0.2      # 4000 draws: ~5 % standard error
    torch.testing.assert_close(draws[..., 5:8].mean(0), post.mean[..., 5:8], atol=3e-3, rtol=0)


def test_two_objects_each_component_takes_its_frame(tmp_path):
    """Two objects on the table, the demos grasp either: each component's frame is its
    object's, and the grasp follows that object (the other object's pose is ignored)."""
    g = torch.Generator().manual_seed(3)
    n = 24
    a = placements(n, 0.0, 0.05, seed=4)
    b = placements(n, 0.0, 0.05, seed=5) + torch.tensor([-0.1, 0.35, 0.0], dtype=torch.float64)
    which = torch.arange(n) % 2
    demos = torch.where(which[:, None, None] == 0, rigid_demos(a, seed=6), rigid_demos(b, seed=6))
    demos[which == 1, :, :3] *= 0.3                     # the two grasps feel different
    ctx = {"a": a, "b": b}
    model = TacProMPMixture(2, SMALL, SMALL_NOISE, num_basis=15, num_steps=T, seed=0,
                            context={"a": 3, "b": 3}, arm_frame="object",
                            frame_context=["a", "b"]).fit(demos, context=ctx)
    del g
    resp = model.responsibilities(demos, context=ctx).argmax(-1)
    comp_of = [int(resp[which == j].mode().values) for j in (0, 1)]
    assert comp_of[0] != comp_of[1]
    assert [int(model.frame_object[c]) for c in comp_of] == [0, 1]
    ta, tb = placements(4, 0.0, 0.05, seed=12), placements(4, 0.0, 0.05, seed=13)
    tb = tb + torch.tensor([-0.1, 0.35, 0.0], dtype=torch.float64)
    for j, truth in ((0, rigid_demos(ta, seed=14)), (1, rigid_demos(tb, seed=14))):
        s = truth[:, -1, :3] * (0.3 if j else 1.0)
        post = model.condition({"tactile": s, "arm": truth[:, 0, 5:]},
                               at={"tactile": -1, "arm": 0}, context={"a": ta, "b": tb})
        assert bool((post.component == comp_of[j]).all())
        err = (post.mean[:, -1, 5:8] - truth[:, -1, 5:8]).norm(dim=-1)
        assert float(err.max()) < 3e-3
    from tacpromp_torch.checkpoint import load_model, save_model
    path = save_model(model, tmp_path / "two.ckpt")
    loaded = load_model(path)
    assert loaded.frame_context == ["a", "b"] and torch.equal(loaded.frame_object,
                                                               model.frame_object)
    again = loaded.condition({"tactile": s, "arm": truth[:, 0, 5:]},
                             at={"tactile": -1, "arm": 0}, context={"a": ta, "b": tb})
    assert torch.equal(again.mean, post.mean)
    with pytest.raises(ValueError, match="different frame objects"):
        model.condition({"arm": truth[0, -1, 5:]}, at={"arm": -1}, context={"a": ta[0], "b": tb[0]})


def test_observing_the_arm_after_the_start_needs_the_frame(trained):
    model = trained["object"]
    poses = placements(1, 0.0, 0.04, seed=15)
    test = rigid_demos(poses, seed=16)
    with pytest.raises(ValueError, match="frame object's pose"):
        model.condition({"arm": test[0, -1, 5:]}, at={"arm": -1})
    # with the pose, conditioning on the final arm pose reproduces it
    post = model.condition({"arm": test[0, -1, 5:]}, at={"arm": -1}, context={"object": poses[0]})
    np.testing.assert_allclose(post.mean[-1, 5:8].numpy(), test[0, -1, 5:8].numpy(), atol=2e-3)


def test_object_frame_variance_is_the_rotated_dense_covariance(trained, block_basis):
    """World variance of the arm = diag(J Sigma_t J^T), Sigma_t the dense model-frame covariance
    of step t's arm pose from the posterior weight covariance, J the frame's Jacobian."""
    model = trained["object"]
    poses = placements(2, 0.01, 0.04, seed=17)
    test = rigid_demos(poses, seed=18)
    post = model.condition({"tactile": test[:, -1, :3], "arm": test[:, 0, 5:]},
                           at={"tactile": -1, "arm": 0}, context={"object": poses})
    psi = torch.as_tensor(block_basis(model))                      # (T*D, P)
    d, p = model.num_channels, model.num_weights
    arm = list(range(5, 12))
    alpha = model.frame_alpha
    for i in range(2):
        cov = post.weight_covariance()[i][:p, :p]
        for t in (0, 10, 20, 35, T - 1):
            rows = psi[[t * d + c for c in arm]]
            sigma = rows @ cov @ rows.T                                 # model frame (7, 7)
            jac = frames.frame_jacobian(alpha[t] * poses[i, 2])
            ref = (jac @ sigma @ jac.T).diagonal()
            torch.testing.assert_close(post.variance[i, t, 5:], ref, atol=1e-12, rtol=1e-9)


@pytest.mark.parametrize("frame", ["object", "start_object"])
def test_framed_variance_kept_per_layout_is_the_dense_covariance_for_new_targets(
        trained, block_basis, frame):
    """The model-frame posterior variance is kept with the prepared observation layout: a later
    call on that layout with other targets and poses still gives diag(J Sigma_t J^T)."""
    model = trained[frame]
    poses = placements(3, 0.0, 0.05, seed=23)
    test = rigid_demos(poses, seed=24)
    at = {"tactile": -1, "arm": 0}
    model.condition({"tactile": test[:1, -1, :3], "arm": test[:1, 0, 5:]}, at=at,
                    context={"object": poses[:1]}).variance       # forms what is kept
    post = model.condition({"tactile": test[1:, -1, :3], "arm": test[1:, 0, 5:]}, at=at,
                           context={"object": poses[1:]})
    psi = torch.as_tensor(block_basis(model))
    d, p = model.num_channels, model.num_weights
    arm = list(range(5, 12))
    for i in range(2):
        cov = post.weight_covariance()[i][:p, :p]
        for t in (0, 12, 30, T - 1):
            rows = psi[[t * d + c for c in arm]]
            jac = frames.frame_jacobian(model.frame_alpha[t] * poses[1 + i, 2])
            ref = (jac @ (rows @ cov @ rows.T) @ jac.T).diagonal()
            torch.testing.assert_close(post.variance[i, t, 5:], ref, atol=1e-12, rtol=1e-9)
            rest = psi[t * d:t * d + 5]                                 # touch and hand
            torch.testing.assert_close(post.variance[i, t, :5], (rest @ cov @ rest.T).diagonal()
                                       * model.scale[:5] ** 2, atol=1e-12, rtol=1e-9)


def test_object_frame_gradients_reach_the_pose_and_float32_works(trained):
    model = trained["object"]
    poses = placements(2, 0.0, 0.04, seed=19)
    test = rigid_demos(poses, seed=20)
    s, a0 = test[:, -1, :3].clone().requires_grad_(True), test[:, 0, 5:]

    def f(s, pose):
        post = model.condition({"tactile": s, "arm": a0}, at={"tactile": -1, "arm": 0},
                               context={"object": pose})
        return post.mean[:, ::7, 5:], post.variance[:, ::7, 5:8]

    assert torch.autograd.gradcheck(f, (s, poses.clone().requires_grad_(True)), eps=1e-6,
                                    atol=1e-6)
    # moving the observed object moves the grasp with it, exactly (d grasp / d x = 1)
    pose = poses[:1].clone().requires_grad_(True)
    grasp = model.condition({"tactile": s[:1].detach(), "arm": a0[:1]},
                            at={"tactile": -1, "arm": 0}, context={"object": pose}).mean[0, -1, 5]
    (g,) = torch.autograd.grad(grasp, pose)
    assert abs(float(g[0, 0]) - 1) < 0.02
    m32 = copy.deepcopy(model).float()
    p32 = m32.condition({"tactile": s[:1].detach().float(), "arm": a0[:1].float()},
                        at={"tactile": -1, "arm": 0}, context={"object": poses[:1].float()})
    assert p32.mean.dtype == torch.float32
    assert float((p32.mean[0, -1, 5:8].double() - test[0, -1, 5:8]).norm()) < 3e-3


def test_object_frame_prior_places_the_grasp_at_the_mean_pose(trained):
    model = trained["object"]
    mean, var = model.trajectory_distribution()
    pose = model.ctx_offset                      # the demos' mean pose
    grasp = torch.cat([pose[:2], torch.zeros(1, dtype=torch.float64)]) + _rz(float(pose[2]), GRASP)
    assert float((mean[0, -1, 5:8] - grasp).norm()) < 2e-3
    assert bool((var >= 0).all())
    # prior draws, each mapped with its own drawn pose: their grasps scatter about that grasp
    # (by the placements' spread, ~3 cm: 400 draws give a standard error ~1.5 mm)
    draws = model.sample(400, generator=torch.Generator().manual_seed(1))
    assert draws.shape == (400, T, 12)
    assert float((draws[:, -1, 5:8].mean(0) - grasp).norm()) < 6e-3
