"""Synthetic multimodal grasping demonstrations for tests and benchmarks.

Each mode (interaction) has its own force level (hard or soft), finger pattern, hand closure and
region of final arm poses. Within a mode a latent grasp point u in [0, 1] moves the final arm pose
along a mode-specific line and raises the fingertip forces, so the final tactile state carries
information about the arm pose. All modes press in the same directions and differ in force level,
so the map from tactile state to arm pose is piecewise linear with jumps: no single Gaussian
(a linear map) represents it, a mixture does.
"""
from __future__ import annotations

import torch

from .orientation import axis_angle_to_quaternion

LAYOUT = {"tactile": 15, "hand": 5, "arm": 7}


def multimodal_demos(n_per_mode: int = 20, n_modes: int = 3, seed: int = 0,
                     length_range=(150, 250), noise_mN: float = 20.0):
    """Returns (demos: list of (T_i, 27) float64 tensors in raw units, labels (N,), latents (N,))."""
    g = torch.Generator().manual_seed(seed)
    mode_gen = torch.Generator().manual_seed(1234)  # the modes themselves are fixed
    bases = torch.rand(n_modes, 3, generator=mode_gen, dtype=torch.float64) * 0.6 - 0.3
    bases[:, 2] = 0.3 + 0.3 * torch.rand(n_modes, generator=mode_gen, dtype=torch.float64)
    dirs = torch.randn(n_modes, 3, generator=mode_gen, dtype=torch.float64)
    dirs = 0.12 * dirs / dirs.norm(dim=-1, keepdim=True)
    fingers = torch.ones(n_modes, 5, dtype=torch.float64)
    fingers[2::3, 3:] = 0.0                     # every third mode grasps with three fingers
    force_dir = torch.randn(5, 3, generator=mode_gen, dtype=torch.float64)
    force_dir = force_dir / force_dir.norm(dim=-1, keepdim=True)
    level = 1.0 + 1.5 * torch.arange(n_modes, dtype=torch.float64)   # [N], one per mode
    hand_close = 0.3 + 1.0 * torch.rand(n_modes, 5, generator=mode_gen, dtype=torch.float64)
    axes = torch.randn(n_modes, 3, generator=mode_gen, dtype=torch.float64)
    angles = torch.rand(n_modes, generator=mode_gen, dtype=torch.float64) * 2.0
    demos, labels, latents = [], [], []
    for mode in range(n_modes):
        for _ in range(n_per_mode):
            u = float(torch.rand((), generator=g, dtype=torch.float64))
            t_len = int(torch.randint(length_range[0], length_range[1] + 1, (), generator=g))
            s = torch.linspace(0, 1, t_len, dtype=torch.float64)
            reach = (s / 0.7).clamp(max=1.0)
            reach = 10 * reach ** 3 - 15 * reach ** 4 + 6 * reach ** 5    # minimum jerk
            start = torch.tensor([0.15, 0.15, 0.55], dtype=torch.float64) + \
                0.1 * (torch.rand(3, generator=g, dtype=torch.float64) - 0.5)
            final = bases[mode] + u * dirs[mode]
            pos = start + reach[:, None] * (final - start)
            q0 = axis_angle_to_quaternion(torch.randn(3, generator=g, dtype=torch.float64), 0.3)
            q1 = axis_angle_to_quaternion(axes[mode], angles[mode] + 0.4 * u)
            quat = (1 - reach[:, None]) * q0 + reach[:, None] * q1
            quat = quat / quat.norm(dim=-1, keepdim=True)
            close = ((s - 0.7) / 0.2).clamp(0, 1)
            hand = close[:, None] * hand_close[mode] * (1 + 0.2 * u)
            force = 1000 * fingers[mode][:, None] * force_dir * (level[mode] + 0.8 * u)
            touch = ((s - 0.8) / 0.15).clamp(0, 1)
            tactile = touch[:, None] * force.reshape(1, 15)
            tactile = tactile + noise_mN * torch.randn(t_len, 15, generator=g,
                                                       dtype=torch.float64) * touch[:, None]
            demos.append(torch.cat([tactile, hand, pos, quat], dim=1))
            labels.append(mode)
            latents.append(u)
    return demos, torch.tensor(labels), torch.tensor(latents, dtype=torch.float64)
