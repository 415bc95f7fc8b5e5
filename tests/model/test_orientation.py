"""Sign-consistent quaternions of the demos (section III-A.3)."""
from __future__ import annotations

import torch


def test_grasps_180_degrees_apart_keep_one_sign_each():
    """A global reference splits a grasp rotated ~180 deg from it between q and -q."""
    from tacpromp_torch.orientation import make_sign_consistent
    g = torch.Generator().manual_seed(0)
    a = torch.tensor([0.27, 0.27, 0.65, -0.65], dtype=torch.float64)
    b = torch.tensor([0.65, -0.65, 0.27, 0.27], dtype=torch.float64)   # a . b ~ 0
    finals = torch.stack([a] * 5 + [b] * 5) + 0.05 * torch.randn(10, 4, generator=g,
                                                                  dtype=torch.float64)
    finals = finals / finals.norm(dim=-1, keepdim=True)
    flips = torch.tensor([1., -1, 1, -1, 1, -1, 1, 1, -1, -1], dtype=torch.float64)
    q = (finals * flips[:, None])[:, None, :].repeat(1, 3, 1)
    aligned, ref = make_sign_consistent(q)
    for group in (slice(0, 5), slice(5, 10)):
        dots = ref[group] @ ref[group].T
        assert bool((dots > 0).all())
    # new demos follow the nearest reference
    new, _ = make_sign_consistent(-q[7:8], ref)
    assert float(new[0, -1] @ ref[7]) > 0
