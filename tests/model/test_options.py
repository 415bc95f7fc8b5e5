"""Every documented value of every enumerated option works: covariance, init,
orientation, LOOCV method, conditioning mode, metric kinds."""
from __future__ import annotations

import itertools

import pytest
import torch

from tacpromp_torch import TacProMPMixture, orientation_error, robot_rmse
from tacpromp_torch.em import COV_MODELS
from tacpromp_torch.mixture import INITS
from tacpromp_torch.selection import METHODS, loocv
from tacpromp_torch.synthetic import multimodal_demos

KW = dict(num_basis=8, num_steps=30)


@pytest.fixture(scope="module")
def demos():
    return multimodal_demos(3, 3, seed=6, length_range=(40, 50))[0]


@pytest.mark.parametrize("covariance, init, orientation",
                         list(itertools.product(COV_MODELS, INITS, ["auto", "arm", None])))
def test_every_model_option_fits_and_conditions(demos, covariance, init, orientation):
    model = TacProMPMixture(3, covariance=covariance, init=init, orientation=orientation,
                            **KW).fit(demos)
    assert model.orientation == (None if orientation is None else "arm")
    for mixture in (False, True):
        post = model.condition({"tactile": demos[1][-1, :15]}, mixture=mixture)
        assert post.mean.shape == (30, 27) and bool(torch.isfinite(post.mean).all())
        assert bool((post.variance >= 0).all())
    if orientation is not None:
        assert torch.allclose(post.mean[:, 23:].norm(dim=-1), torch.ones(30, dtype=torch.float64))


def test_orientation_none_keeps_a_joint_group_unnormalised():
    g = torch.Generator().manual_seed(0)
    demos = torch.randn(6, 20, 4, generator=g, dtype=torch.float64).cumsum(1)
    model = TacProMPMixture(2, {"tactile": 2, "arm": 2}, orientation=None, num_basis=5,
                            num_steps=20).fit(demos)
    assert model.orientation is None and model.quat_ref.numel() == 0


@pytest.mark.parametrize("method", METHODS)
def test_every_loocv_method(demos, method):
    res = loocv(demos, [1, 2], method=method, **KW)
    assert set(res.errors) == {1, 2} and all(bool(torch.isfinite(e).all())
                                            for e in res.errors.values())


@pytest.mark.parametrize("kind", ["euclidean", "geodesic"])
def test_every_orientation_error_kind(kind):
    q = torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64)
    assert float(orientation_error(q, -q, kind)) == pytest.approx(0.0, abs=1e-7)


@pytest.mark.parametrize("arm, keys", [("pose", {"hand", "arm_position", "arm_orientation",
                                                 "arm_orientation_geodesic"}),
                                       ("joints", {"hand", "arm_joints"})])
def test_every_robot_rmse_arm_kind(arm, keys):
    x = torch.zeros(10, 27, dtype=torch.float64)
    x[:, 23] = 1
    assert set(robot_rmse(x, x.clone(), arm=arm)) == keys


@pytest.mark.parametrize("call, match", [
    (lambda: orientation_error(torch.ones(4), torch.ones(4), "angle"), "unknown orientation"),
    (lambda: robot_rmse(torch.zeros(3, 27), torch.zeros(3, 27), arm="hand"), "arm must be"),
])
def test_unknown_option_values_are_refused(call, match):
    with pytest.raises(ValueError, match=match):
        call()
