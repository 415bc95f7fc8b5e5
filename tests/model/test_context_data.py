"""Static context in the dataset format: written as (T, c) arrays, read as the context of a fit."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from tacpromp_torch import Demonstration, load_dataset, save_dataset


def _demos(poses, lengths):
    out = []
    for pose, t in zip(poses, lengths):
        arrays = {"tactile": np.zeros((t, 15)), "hand": np.zeros((t, 5)),
                  "arm_pose": np.tile([0.4, 0, 0.3, 1, 0, 0, 0], (t, 1)),
                  "context_toy": np.tile(pose, (t, 1))}
        out.append(Demonstration(arrays))
    return out


def test_context_round_trips_through_a_dataset(tmp_path):
    poses = np.random.default_rng(0).normal(size=(3, 3))
    save_dataset(tmp_path / "d", _demos(poses, [5, 7, 6]),
                 info={"context": {"groups": {"object": "context_toy"}}})
    ds = load_dataset(tmp_path / "d")
    ctx = ds.context()
    assert list(ctx) == ["object"]
    np.testing.assert_array_equal(ctx["object"].numpy(), poses)
    assert ctx["object"].dtype == torch.float64
    again = ds.context({"toy": "context_toy"}, dtype=torch.float32)
    assert again["toy"].dtype == torch.float32 and again["toy"].shape == (3, 3)


def test_bad_context_arrays_raise(tmp_path):
    poses = np.zeros((2, 3))
    demos = _demos(poses, [4, 4])
    demos[1].arrays["context_toy"][2, 0] = 1.0                       # moves during the demo
    save_dataset(tmp_path / "d", demos)
    ds = load_dataset(tmp_path / "d")
    with pytest.raises(ValueError, match="declares no context"):
        ds.context()
    with pytest.raises(ValueError, match="changes over time"):
        ds.context({"object": "context_toy"})
    with pytest.raises(ValueError, match="no context array"):
        ds.context({"object": "context_mug"})
    with pytest.raises(ValueError, match="map group names"):
        ds.context({"object": 3})
