"""Streamed fitting (``fit_stream``) against the in-memory fit of the same demonstrations, and
its input checks."""
from __future__ import annotations

import pytest
import torch

from tacpromp_torch import TacProMP, TacProMPMixture
from tacpromp_torch.synthetic import multimodal_demos


def _demos(n_per_mode=8, seed=0):
    demos, _, _ = multimodal_demos(n_per_mode=n_per_mode, n_modes=3, seed=seed)
    demos = [d.clone() for d in demos]
    for i in (2, 5, 11):                 # whole demos with the other quaternion sign
        demos[i][:, -4:] *= -1
    return demos


def _chunks(items, size):
    return [items[i:i + size] for i in range(0, len(items), size)]


def _assert_same_fit(a, b, tol=1e-8):
    for name in ("offset", "scale", "quat_ref", "mean", "log_weights", "sigma2", "prior_var"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name), rtol=tol, atol=tol,
                                   msg=name)
    # the span's basis is defined up to signs: compare the component covariances in P space
    cov = lambda m: m.factor @ m.core @ m.factor.T  # noqa: E731
    torch.testing.assert_close(cov(a), cov(b), rtol=tol, atol=tol)
    assert a.log_likelihood_ == pytest.approx(b.log_likelihood_, rel=tol, abs=tol)


def test_streamed_mixture_equals_in_memory_fit():
    demos = _demos()
    kw = dict(num_basis=10, num_steps=50, seed=0, n_init=2)
    whole = TacProMPMixture(3, **kw).fit(demos)
    streamed = TacProMPMixture(3, **kw).fit_stream(_chunks(demos, 5))   # uneven last chunk
    _assert_same_fit(streamed, whole)
    target = {"tactile": demos[4][-1, :15]}
    torch.testing.assert_close(streamed.condition(target).mean, whole.condition(target).mean,
                               rtol=1e-8, atol=1e-8)


def test_streamed_fit_with_context_and_randomised_span_equals_in_memory_fit():
    demos = _demos(n_per_mode=14, seed=1)                                 # 42 demos
    g = torch.Generator().manual_seed(0)
    ctx = torch.randn(len(demos), 3, generator=g, dtype=torch.float64)
    kw = dict(num_basis=10, num_steps=50, max_rank=2, context={"object": 3})  # svd_lowrank
    whole = TacProMP(**kw).fit(demos, context={"object": ctx})
    pairs = [(d, {"object": c}) for d, c in zip(_chunks(demos, 10), _chunks(ctx, 10))]
    streamed = TacProMP(**kw).fit_stream(pairs)
    _assert_same_fit(streamed, whole)
    for name in ("ctx_offset", "ctx_scale"):
        torch.testing.assert_close(getattr(streamed, name), getattr(whole, name), rtol=1e-12,
                                   atol=1e-12)


def test_streamed_float32_demos_give_a_float32_model_equal_to_fit():
    demos = [d.float() for d in _demos()]
    kw = dict(num_basis=10, num_steps=50)
    whole = TacProMP(**kw).fit(demos)
    streamed = TacProMP(**kw).fit_stream(_chunks(demos, 7))
    assert streamed.mean.dtype == torch.float32
    _assert_same_fit(streamed, whole, tol=1e-6)


def test_stream_input_checks():
    demos = _demos()
    model = TacProMP(num_basis=10, num_steps=50)
    with pytest.raises(ValueError, match="re-iterable"):
        model.fit_stream(iter(_chunks(demos, 5)))
    with pytest.raises(ValueError, match="re-iterable"):
        model.fit_stream(c for c in _chunks(demos, 5))
    with pytest.raises(ValueError, match="no demonstrations"):
        model.fit_stream([])
    with pytest.raises(ValueError, match="need at least"):
        TacProMPMixture(3, num_basis=10, num_steps=50).fit_stream([demos[:2]])
    with pytest.raises(ValueError, match="context given to a model without context"):
        model.fit_stream([(demos[:5], torch.zeros(5, 3))])
    framed = TacProMP(num_basis=10, num_steps=50, context={"object": 3}, arm_frame="object")
    with pytest.raises(ValueError, match="arm_frame"):
        framed.fit_stream([(demos[:5], torch.zeros(5, 3))])

    class Growing:                       # yields more demos on the second pass
        calls = 0

        def __iter__(self):
            Growing.calls += 1
            yield demos[:6]
            if Growing.calls > 1:
                yield demos[6:9]
    with pytest.raises(ValueError, match="changed between the two passes"):
        model.fit_stream(Growing())


@pytest.mark.filterwarnings("ignore")
def test_lightning_fits_streamed_chunks_and_context_like_the_plain_fit():
    L = pytest.importorskip("lightning")
    from tacpromp_torch.lightning import DemoDataModule, EMModule
    demos = _demos()
    g = torch.Generator().manual_seed(3)
    ctx = torch.randn(len(demos), 2, generator=g, dtype=torch.float64)
    config = dict(n_components=3, num_basis=10, num_steps=50, seed=0, n_init=2)

    def run(model, datamodule):
        L.Trainer(accelerator="cpu", devices=1, max_epochs=model.max_iter + 1, logger=False,
                  enable_checkpointing=False, enable_progress_bar=False,
                  enable_model_summary=False, use_distributed_sampler=False).fit(
            EMModule(model), datamodule=datamodule)
        return model
    streamed = run(TacProMPMixture(**config), DemoDataModule(chunks=_chunks(demos, 5),
                                                             batch_size=7))
    _assert_same_fit(streamed, TacProMPMixture(**config).fit(demos))
    with_ctx = run(TacProMPMixture(**config, context={"object": 2}),
                   DemoDataModule(demos, 64, context={"object": ctx}))
    plain = TacProMPMixture(**config, context={"object": 2}).fit(demos, context={"object": ctx})
    for name, value in plain.state_dict().items():
        assert torch.equal(with_ctx.state_dict()[name], value), name
    with pytest.raises(ValueError, match="one of them"):
        DemoDataModule()


def test_fit_stream_of_a_dataset_on_disk_equals_fit_of_the_loaded_dataset(tmp_path):
    import numpy as np
    from tacpromp_torch import Demonstration, load_dataset, save_dataset
    from tacpromp_torch.data import DemoChunks
    demos = _demos()
    g = np.random.default_rng(0)
    records = [Demonstration({"tactile": d[:, :15].numpy(), "hand": d[:, 15:20].numpy(),
                              "arm_pose": d[:, 20:].numpy(),
                              "context_toy": np.tile(g.normal(size=3), (len(d), 1))})
               for d in demos]
    save_dataset(tmp_path / "d", records, info={"context": {"groups": {"object": "context_toy"}}})
    layout = {"tactile": 15, "hand": 5, "arm": 7}
    ds = load_dataset(tmp_path / "d")
    kw = dict(num_basis=10, num_steps=50, context={"object": 3})
    whole = TacProMP(**kw).fit(ds.trajectories(layout), context=ds.context())
    chunks = DemoChunks(tmp_path / "d", layout, chunk_size=4, context=True)
    assert len(chunks) == len(demos)
    _assert_same_fit(TacProMP(**kw).fit_stream(chunks), whole)
    with pytest.raises(ValueError, match="chunk_size"):
        DemoChunks(tmp_path / "d", layout, chunk_size=0)


def test_sign_chain_in_batches_equals_make_sign_consistent():
    from tacpromp_torch.mixture import SignChain
    from tacpromp_torch.orientation import make_continuous, make_sign_consistent
    g = torch.Generator().manual_seed(4)
    q = torch.randn(150, 6, 4, generator=g, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    q[::3] *= -1
    ref_q, ref_finals = make_sign_consistent(q)
    chain = SignChain()
    cont = make_continuous(q)
    signs = torch.cat([chain.extend(cont[i:i + 40, -1]) for i in range(0, 150, 40)])
    assert torch.equal(cont * signs[:, None, None], ref_q)
    assert torch.equal(chain.aligned(), ref_finals)
