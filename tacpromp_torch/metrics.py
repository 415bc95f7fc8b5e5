"""Error measures of section II-E: ATRE (eq. 11) and the robot RMSE (eq. 12)."""
from __future__ import annotations

from typing import Mapping

import torch
from torch import Tensor

from .layout import ChannelLayout
from .orientation import geodesic_angle


def atre(desired: Tensor, real: Tensor, squared: bool = False) -> Tensor:
    """Anticipated Tactile Response Error, eq. (11): sum over the selected steps of the distance
    between desired and reproduced tactile states.

    ``desired``, ``real``: (..., n_t, n) or (..., n) (one step). With ``squared=True`` the squared
    Euclidean norm exactly as eq. (11) is printed; the default sums the norms themselves, which
    carries the unit of the forces (the paper's Tables I-II report Delta_s in N). Units follow the
    inputs (pass N to get N).
    """
    diff = (desired - real)
    if diff.ndim == 1:
        diff = diff[None]
    dist = diff.norm(dim=-1)
    return (dist ** 2 if squared else dist).sum(-1)


def rmse(desired: Tensor, real: Tensor) -> Tensor:
    """sqrt(1/N sum_t ||desired_t - real_t||^2) over trajectories (..., T, c): (...)."""
    return ((desired - real) ** 2).sum(-1).mean(-1).sqrt()


def orientation_error(desired: Tensor, real: Tensor, kind: str = "euclidean") -> Tensor:
    """Per-step orientation error between quaternions (..., 4).

    ``"euclidean"``: the paper's ||q* - q|| (taken over the sign that represents the same
    rotation, min(||q* - q||, ||q* + q||)); ``"geodesic"``: the rotation angle in rad.
    """
    if kind == "euclidean":
        return torch.minimum((desired - real).norm(dim=-1), (desired + real).norm(dim=-1))
    if kind == "geodesic":
        return geodesic_angle(desired, real)
    raise ValueError(f"unknown orientation error {kind!r}: use 'euclidean' or 'geodesic'")


def robot_rmse(desired: Tensor, real: Tensor, layout: Mapping[str, int] | None = None,
               arm: str = "pose") -> dict[str, Tensor]:
    """Robot RMSE of eq. (12) between full trajectories (..., T, D) in ``layout`` order (group ->
    size; default ``{"tactile": 15, "hand": 5, "arm": 7}``).

    Returns ``hand`` (Delta_h, rad) and, for ``arm="pose"``, ``arm_position`` (Delta_a^p, m),
    ``arm_orientation`` (Delta_a^o, Euclidean) and ``arm_orientation_geodesic`` (rad, the RMS of
    the rotation angle); for ``arm="joints"`` ``arm_joints`` (rad).
    """
    channels = ChannelLayout(layout)
    sl, d = channels.slices, channels.num_channels
    if desired.shape != real.shape or desired.shape[-1] != d:
        raise ValueError(f"trajectories must both be (..., T, {d}); got "
                         f"{tuple(desired.shape)} and {tuple(real.shape)}")
    out = {"hand": rmse(desired[..., sl["hand"]], real[..., sl["hand"]])}
    a_d, a_r = desired[..., sl["arm"]], real[..., sl["arm"]]
    if arm == "pose":
        out["arm_position"] = rmse(a_d[..., :3], a_r[..., :3])
        for key, kind in (("arm_orientation", "euclidean"),
                          ("arm_orientation_geodesic", "geodesic")):
            e = orientation_error(a_d[..., 3:7], a_r[..., 3:7], kind)
            out[key] = (e ** 2).mean(-1).sqrt()
    elif arm == "joints":
        out["arm_joints"] = rmse(a_d, a_r)
    else:
        raise ValueError(f"arm must be 'pose' or 'joints', got {arm!r}")
    return out
