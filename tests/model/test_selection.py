"""Leave-one-out cross-validation (section III-A.2) against separate fits."""
from __future__ import annotations

import pytest
import torch

from tacpromp_torch import TacProMP, loocv_rmse


def test_loocv_rmse_drops_with_components(multimodal):
    train = multimodal[0][::2]
    scores = loocv_rmse(train, n_components=[1, 3], num_basis=20, num_steps=60)
    assert set(scores) == {1, 3}
    assert scores[3][0] < scores[1][0]


def test_loocv_fold_equals_a_separate_fit(multimodal):
    """A batched LOOCV fold predicts what fitting on the other demos and conditioning gives."""
    from tacpromp_torch.selection import loocv
    train = multimodal[0][::3]
    kw = dict(num_basis=12, num_steps=50, scale_groups=())  # no data-dependent scaling
    res = loocv(train, [1], **kw)
    for i in (0, 5):
        rest = [d for j, d in enumerate(train) if j != i]
        model = TacProMP(**kw).fit(rest)
        post = model.condition({"tactile": train[i][-1, :15]})
        assert torch.allclose(res.predictions[1][i], post.mean, atol=1e-8)
        truth = model.preprocess([train[i]])[0][0]
        robot = slice(15, 27)
        err = ((post.mean[:, robot] - truth[:, robot]) ** 2).sum(-1).mean().sqrt()
        assert float(res.errors[1][i]) == pytest.approx(float(err), abs=1e-8)


def test_loocv_update_is_close_to_refitting_every_fold(multimodal):
    from tacpromp_torch.selection import loocv
    train = multimodal[0][::2]
    kw = dict(num_basis=15, num_steps=50)
    upd = loocv(train, [1, 3], method="update", **kw).summary()
    ref = loocv(train, [1, 3], method="refit", **kw).summary()
    assert upd[1][0] == pytest.approx(ref[1][0], rel=1e-9)        # exact for one component
    assert upd[3][0] == pytest.approx(ref[3][0], rel=0.05)
