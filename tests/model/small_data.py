"""The small layout and demos shared by the model tests' fixtures and test files (a plain module:
``from conftest import ...`` would pick whichever conftest pytest imported last)."""
from __future__ import annotations

import torch

SMALL = {"tactile": 3, "hand": 2, "arm": 7}
SMALL_NOISE = {"tactile": 1e-2, "hand": 1e-3, "arm": 1e-4}


def _small_demos(n=12, t=40, seed=0):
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
