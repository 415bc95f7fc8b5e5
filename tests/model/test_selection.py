"""Leave-one-out cross-validation (section III-A.2): the default is a true leave-one-out, equal to
separate fits that never see the held-out demo."""
from __future__ import annotations

import pytest
import torch

from tacpromp_torch import TacProMPMixture, loocv_rmse
from tacpromp_torch.selection import METHODS, loocv
from tacpromp_torch.synthetic import multimodal_demos

KW = dict(num_basis=12, num_steps=50)


@pytest.fixture(scope="module")
def demos():
    return multimodal_demos(5, 3, seed=4)[0]          # 15 demos, 3 modes


def test_loocv_rmse_drops_with_components(multimodal):
    train = multimodal[0][::2]
    scores = loocv_rmse(train, n_components=[1, 3], num_basis=20, num_steps=60)
    assert set(scores) == {1, 3}
    assert scores[3][0] < scores[1][0]


@pytest.mark.parametrize("k", [1, 2, 3, 4, 6])
def test_exact_loocv_equals_independent_fits_on_the_other_demos(demos, k):
    """Every fold is a fresh fit (own scaler, quaternion reference, span, restarts) of the N - 1
    other demos with the same seed, conditioned on the held-out demo's final tactile state."""
    res = loocv(demos, [k], **KW)
    robot = slice(15, 27)
    for i in range(len(demos)):
        rest = [d for j, d in enumerate(demos) if j != i]
        model = TacProMPMixture(k, **KW).fit(rest)
        post = model.condition({"tactile": demos[i][-1, :15]})
        assert int(res.components[k][i]) == int(post.component)
        assert torch.allclose(res.predictions[k][i], post.mean, rtol=0, atol=1e-8)
        truth = model.preprocess([demos[i]])[0][0]
        assert torch.allclose(res.ground_truth[i], truth, rtol=0, atol=1e-12)
        err = ((post.mean[:, robot] - truth[:, robot]) ** 2).sum(-1).mean().sqrt()
        assert float(res.errors[k][i]) == pytest.approx(float(err), abs=1e-8)


@pytest.mark.parametrize("method", ["exact", "update"])
def test_grasp_score_is_the_robot_error_at_the_conditioned_step(demos, method):
    """``summary("grasp")``: per held-out demo the norm of the predicted hand + arm state's
    error at the step conditioned on (here the last), recomputed here from a separate fit."""
    res = loocv(demos, [2], method=method, **KW)
    robot = list(range(15, 27))
    assert res.robot == robot and res.at == -1
    grasp = res.grasp_errors()[2]
    for i in (0, 7) if method == "exact" else ():
        model = TacProMPMixture(2, **KW).fit([d for j, d in enumerate(demos) if j != i])
        post = model.condition({"tactile": demos[i][-1, :15]})
        truth = model.preprocess([demos[i]])[0][0]
        assert float(grasp[i]) == pytest.approx(float((post.mean[-1, 15:] - truth[-1, 15:]).norm()),
                                                abs=1e-8)
    direct = (res.predictions[2][:, -1, 15:] - res.ground_truth[:, -1, 15:]).norm(dim=-1)
    assert torch.allclose(grasp, direct, rtol=0, atol=0)
    mean, std = res.summary("grasp")[2]
    assert mean == pytest.approx(float(direct.mean())) and std == pytest.approx(float(direct.std()))
    assert res.summary("trajectory") == res.summary()
    with pytest.raises(ValueError, match="score must be one of"):
        res.summary("final")


def test_held_out_prediction_ignores_everything_of_the_held_out_demo_but_its_target(demos):
    """Perturb the held-out demo everywhere except the conditioning target (its final tactile
    state): its prediction must not move. (With the shared full-data preprocessing of the
    approximations it does.)"""
    i, k = 4, 3
    base = loocv(demos, [k], **KW)
    changed = [d.clone() for d in demos]
    g = torch.Generator().manual_seed(0)
    d = changed[i]
    target = d[-1, :15].clone()
    d[:, :15] += 500 * torch.randn(d.shape[0], 15, generator=g, dtype=d.dtype)   # tactile
    d[:, 15:23] += torch.randn(d.shape[0], 8, generator=g, dtype=d.dtype)        # hand, arm
    d[-1, :15] = target
    moved = loocv(changed, [k], **KW)
    assert torch.allclose(moved.predictions[k][i], base.predictions[k][i], rtol=0, atol=1e-10)
    # the other folds do see demo i among their training demos
    assert not torch.allclose(moved.predictions[k][0], base.predictions[k][0], atol=1e-6)
    approx = [loocv(x, [k], method="update", **KW).predictions[k][i] for x in (demos, changed)]
    assert not torch.allclose(*approx, atol=1e-6)


@pytest.mark.parametrize("method", METHODS)
def test_every_method_runs_and_update_is_exact_for_one_component(demos, method):
    res = loocv(demos, [1, 2], method=method, **KW).summary()
    assert set(res) == {1, 2} and all(v[0] > 0 for v in res.values())
    if method != "exact":
        exact = loocv(demos, [1], **KW).summary()
        # the approximations share the full-data scaler and span; one component, same model
        assert res[1][0] == pytest.approx(exact[1][0], rel=0.05)


@pytest.mark.parametrize("bad, match", [
    (dict(method="refit"), "method must be one of"),
    (dict(n_components=[15]), "components cannot be fit"),
    (dict(n_components=[0]), "components cannot be fit"),
    (dict(workers=0), "workers must be a positive int"),
    (dict(workers=1.5), "workers must be a positive int"),
])
def test_bad_loocv_arguments_are_refused(demos, bad, match):
    args = dict(n_components=[1], **KW)
    args.update(bad)
    with pytest.raises(ValueError, match=match):
        loocv(demos, **args)


def test_folds_whose_spans_differ_in_rank_are_exact_too(demos):
    """With a demo duplicated, the folds leaving out one copy keep a span of lower rank than the
    others: they run in their own batch and still equal separate fits."""
    dup = list(demos[:8]) + [demos[3].clone()]
    res = loocv(dup, [2], **KW)
    ranks = set()
    for i in range(len(dup)):
        rest = [d for j, d in enumerate(dup) if j != i]
        model = TacProMPMixture(2, **KW).fit(rest)
        ranks.add(model.factor.shape[1])
        post = model.condition({"tactile": dup[i][-1, :15]})
        assert torch.allclose(res.predictions[2][i], post.mean, rtol=0, atol=1e-8)
    assert len(ranks) == 2


def test_parallel_batches_give_the_same_loocv_bit_for_bit(demos):
    """``workers`` only runs the fold batches side by side: every number is the one computed by a
    single worker."""
    args = dict(n_components=[2, 6], fold_chunk=4, **KW)
    one, two = loocv(demos, **args), loocv(demos, workers=2, **args)
    for k in (2, 6):
        assert torch.equal(one.predictions[k], two.predictions[k])
        assert torch.equal(one.components[k], two.components[k])
        assert torch.equal(one.errors[k], two.errors[k])
