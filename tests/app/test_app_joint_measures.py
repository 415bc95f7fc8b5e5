"""A joint-angle arm (``data.arm=joints``) is scored with the paper's Cartesian measures too:
the flange by FK of both joint trajectories, beside the joint RMSE."""
from __future__ import annotations

import numpy as np
import torch

from sim.kinematics import forward_kinematics
from sim.robot import ARM_HOME
from tacpromp_app.evaluation import robot_errors
from tacpromp_torch.layout import ChannelLayout


def _trajectories(steps=25, seed=0):
    g = torch.Generator().manual_seed(seed)
    layout = ChannelLayout({"tactile": 15, "hand": 5, "arm": 7})
    arm = layout.slices["arm"]
    phase = torch.linspace(0, 1, steps, dtype=torch.float64)[:, None]
    want = torch.randn(steps, 27, generator=g, dtype=torch.float64)
    want[:, arm] = torch.as_tensor(ARM_HOME) + 0.4 * torch.sin(3 * phase + torch.arange(7))
    got = want.clone()
    got[:, arm] += 0.05 * torch.randn(steps, 7, generator=g, dtype=torch.float64)
    got[:, layout.slices["hand"]] += 0.1
    return layout, want, got


def test_joint_arm_gets_flange_position_and_orientation_errors():
    layout, want, got = _trajectories()
    arm = layout.slices["arm"]
    out = robot_errors("joints", want, got, layout)
    pw, pg = (forward_kinematics(x[:, arm]).numpy() for x in (want, got))
    dist = np.linalg.norm(pw[:, :3] - pg[:, :3], axis=1)           # m, per step
    np.testing.assert_allclose(out["arm_position_cm_traj"], 100 * np.sqrt((dist ** 2).mean()),
                               rtol=1e-10)
    np.testing.assert_allclose(out["arm_position_cm"], 100 * dist[-1], rtol=1e-10)
    # the rotation angle between the two flange orientations at the final step
    dot = abs(float(np.dot(pw[-1, 3:], pg[-1, 3:])))
    np.testing.assert_allclose(out["arm_orientation_geodesic_rad"],
                               2 * np.arccos(min(1.0, dot)), rtol=1e-7, atol=1e-9)
    joint_rms = np.sqrt(((want[:, arm] - got[:, arm]).numpy() ** 2).sum(-1).mean())
    np.testing.assert_allclose(out["arm_joints_rad_traj"], joint_rms, rtol=1e-10)
    np.testing.assert_allclose(out["hand_rad_traj"], 0.1 * np.sqrt(5), rtol=1e-10)
    assert out["arm_position_cm"] > 0.1      # the perturbation moves the flange


def test_joint_arm_measures_vanish_for_the_same_motion():
    layout, want, _ = _trajectories(seed=1)
    out = robot_errors("joints", want, want.clone(), layout)
    assert all(abs(v) < 1e-7 for v in out.values()), out
