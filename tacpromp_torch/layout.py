"""Named channel groups in a fixed order and their measurement noise (section II-C)."""
from __future__ import annotations

import math
from typing import Mapping

import torch

DEFAULT_LAYOUT = {"tactile": 15, "hand": 5, "arm": 7}
# Table III, in the model's (normalised) units.
DEFAULT_NOISE = {"tactile": 1e-2, "hand": 1e-3, "arm": 1e-4}


class ChannelLayout:
    """Ordered channel groups, e.g. ``{"tactile": 15, "hand": 5, "arm": 7}``.

    Each group owns a contiguous slice of the D = sum(sizes) channels and its own measurement
    noise variance: together these give the block-diagonal Sigma_y* of section II-C.
    """

    def __init__(self, layout: Mapping[str, int] | None = None,
                 noise: Mapping[str, float] | None = None):
        if layout is not None and not isinstance(layout, Mapping):
            raise ValueError(f"layout must be a mapping {{group: size}}, got {layout!r}")
        if noise is not None and not isinstance(noise, Mapping):
            raise ValueError(f"noise must be a mapping {{group: variance}}, got {noise!r}")
        layout = dict(DEFAULT_LAYOUT if layout is None else layout)
        if not layout:
            raise ValueError("layout must name at least one channel group")
        for name, size in layout.items():
            if not isinstance(name, str) or not isinstance(size, int) or isinstance(size, bool) \
                    or size < 1:
                raise ValueError(f"layout entry {name!r}: {size!r} must be a positive int size")
        self.sizes = layout
        noise = dict(noise or {})
        unknown = set(noise) - set(layout)
        if unknown:
            raise ValueError(f"noise names unknown channel group(s) {sorted(unknown)}; "
                             f"the layout has {list(layout)}")
        self.noise = {}
        for name in layout:
            raw = noise.get(name, DEFAULT_NOISE.get(name, 1e-3))
            try:
                value = float(raw)
            except (TypeError, ValueError):
                value = math.nan
            if isinstance(raw, bool) or not (math.isfinite(value) and value > 0):
                raise ValueError(f"noise for group {name!r} must be a finite number > 0, got "
                                 f"{raw!r}")
            self.noise[name] = value
        self.slices = {}
        start = 0
        for name, size in layout.items():
            self.slices[name] = slice(start, start + size)
            start += size
        self.num_channels = start

    def __repr__(self) -> str:
        return f"ChannelLayout({self.sizes}, noise={self.noise})"

    def channels(self, group: str) -> list[int]:
        if group not in self.slices:
            raise ValueError(f"unknown channel group {group!r}; the layout has {list(self.sizes)}")
        s = self.slices[group]
        return list(range(s.start, s.stop))

    def noise_vector(self, device=None, dtype=torch.float64) -> torch.Tensor:
        """Per-channel measurement noise variance (D,): the diagonal of Sigma_y*."""
        return torch.cat([torch.full((size,), self.noise[name], device=device, dtype=dtype)
                          for name, size in self.sizes.items()])
