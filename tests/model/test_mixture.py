"""The mixture of Tactile ProMPs: mode recognition, dtypes and devices, bad demonstrations."""
from __future__ import annotations

import pytest
import torch

from tacpromp_torch import TacProMP, TacProMPMixture
from tacpromp_torch.synthetic import multimodal_demos


def test_mixture_recognises_modes_and_beats_a_single_primitive(multimodal):
    train, labels, test, test_labels = multimodal
    mix = TacProMPMixture(6, seed=0).fit(train)
    single = TacProMP().fit(train)
    # which mode does each component stand for? (training labels, evaluation only)
    resp = mix.responsibilities(train).argmax(-1)
    comp_mode = {int(c): int(torch.mode(labels[resp == c]).values) for c in resp.unique()}
    targets = torch.stack([d[-1, :15] for d in test])
    post_mix = mix.condition({"tactile": targets})
    post_one = single.condition({"tactile": targets})
    recognised = [comp_mode.get(int(c), -1) for c in post_mix.component]
    assert recognised == test_labels.tolist()
    truth = mix.preprocess(test)[0]
    arm = slice(20, 23)
    rmse_mix = ((post_mix.mean[:, :, arm] - truth[:, :, arm]) ** 2).sum(-1).mean(-1).sqrt()
    rmse_one = ((post_one.mean[:, :, arm] - truth[:, :, arm]) ** 2).sum(-1).mean(-1).sqrt()
    # the whole path (its start is random and unpredictable from touch) and the grasp pose
    assert float(rmse_mix.mean()) < 0.7 * float(rmse_one.mean())
    grasp_mix = (post_mix.mean[:, -1, arm] - truth[:, -1, arm]).norm(dim=-1)
    grasp_one = (post_one.mean[:, -1, arm] - truth[:, -1, arm]).norm(dim=-1)
    assert float(grasp_mix.mean()) < 0.3 * float(grasp_one.mean())


def test_float32_close_to_float64_and_dtype_follows():
    import copy
    demos, _, _ = multimodal_demos(8, 3, seed=2)
    m64 = TacProMPMixture(3, num_basis=10, num_steps=50).fit(demos)
    m32 = copy.deepcopy(m64).float()
    s = demos[4][-1, :15]
    p64, p32 = m64.condition({"tactile": s}), m32.condition({"tactile": s.float()})
    assert p32.mean.dtype == torch.float32 and p64.mean.dtype == torch.float64
    assert int(p32.component) == int(p64.component)
    scale = p64.mean.abs().amax(0) + 1e-3
    assert bool(((p32.mean.double() - p64.mean).abs() <= 1e-4 * scale).all())
    # fitting on float32 demos gives a float32 model with (nearly) the same posterior
    f32 = TacProMPMixture(3, num_basis=10, num_steps=50).fit([d.float() for d in demos])
    assert f32.mean.dtype == torch.float32 and f32.basis.dtype == torch.float32
    q = f32.condition({"tactile": s.float()})
    assert q.mean.dtype == torch.float32
    assert bool(((q.mean.double() - p64.mean).abs() <= 1e-3 * scale).all())


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_follows_the_inputs():
    demos, _, _ = multimodal_demos(8, 3, seed=2)
    model = TacProMPMixture(3, num_basis=10, num_steps=50).fit([d.cuda() for d in demos])
    post = model.condition({"tactile": demos[0][-1, :15].cuda()})
    assert post.mean.is_cuda
    cpu = TacProMPMixture(3, num_basis=10, num_steps=50).fit(demos)
    assert torch.allclose(post.mean.cpu(), cpu.condition({"tactile": demos[0][-1, :15]}).mean,
                          atol=1e-6)


@pytest.mark.parametrize("make, match", [
    (lambda d: d[:, :, :26], "channels"),
    (lambda d: d.index_put_((torch.tensor(0), torch.tensor(3), torch.tensor(2)),
                            torch.tensor(float("nan"), dtype=torch.float64)), "NaN"),
    (lambda d: [x for x in d[:, :1]], "at least 2"),
    (lambda d: d[:2], "components"),
    (lambda d: d[0], "one array"),
])
def test_bad_demos_give_clear_errors(make, match):
    demos = torch.stack(multimodal_demos(2, 3, seed=0, length_range=(50, 50))[0])
    with pytest.raises(ValueError, match=match):
        TacProMPMixture(3, num_basis=8, num_steps=30).fit(make(demos.clone()))


def test_fit_with_weight_seeded_restarts_only():
    demos, _, _ = multimodal_demos(6, 3, seed=3)
    calls = []
    model = TacProMPMixture(3, num_basis=10, num_steps=50, init="weights").fit(
        demos, callback=lambda it, ll: calls.append((it, ll)))
    assert model.fitted and model.n_iter_ == len(model.history_) == len(calls)
    assert [it for it, _ in calls] == list(range(1, model.n_iter_ + 1))
    assert calls[-1][1] >= model.history_[-1] - 1e-9      # the best restart at the end
