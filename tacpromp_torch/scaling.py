"""Min-max feature scaling of tactile responses (section II-F, eq. 13)."""
from __future__ import annotations

import torch
from torch import Tensor


def fit_minmax(trajectories: Tensor, channels: list[int], eps: float = 1e-9
               ) -> tuple[Tensor, Tensor]:
    """Per-channel ``offset`` and ``scale`` (D,) so that y' = (y - offset) / scale.

    Channels in ``channels`` are mapped by eq. (13), s' = (s - min s) / (max s - min s), to [0, 1]
    over the training demos (N, T, D); every other channel keeps its raw units (offset 0, scale 1).
    A channel that is constant in the data (a finger that never touches) gets scale 1, so it is
    shifted to 0 and never divided by zero.
    """
    d = trajectories.shape[-1]
    offset = torch.zeros(d, device=trajectories.device, dtype=trajectories.dtype)
    scale = torch.ones_like(offset)
    if channels:
        flat = trajectories[..., channels].reshape(-1, len(channels))
        lo, hi = flat.min(0).values, flat.max(0).values
        span = hi - lo
        offset[channels] = lo
        scale[channels] = torch.where(span > eps * (1 + hi.abs()), span, torch.ones_like(span))
    return offset, scale
