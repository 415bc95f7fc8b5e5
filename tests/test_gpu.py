"""The GPU path: the scale benchmark's configuration fitted and conditioned on CUDA, in float32
and float64, against the same on the CPU. Marked ``gpu`` (skipped by the default run and on
machines without CUDA): ``python -m pytest -m gpu``."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

pytestmark = [pytest.mark.gpu,
              pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")]

sys.path.insert(0, str(Path(__file__).parent / "benchmarks"))


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_scale_benchmark_runs_on_cuda(dtype):
    from bench_scale import one
    row = one(60, 27, 3, 50, 10, device="cuda", dtype=dtype)
    assert row["device"] == "cuda" and row["peak_gpu_mb"] > 0
    assert row["fit_single_s"] > 0 and row["condition_mixture_ms"] > 0


@pytest.mark.parametrize("dtype, tol", [(torch.float64, 1e-8), (torch.float32, 1e-3)])
def test_cuda_posterior_matches_cpu(dtype, tol):
    from tacpromp_torch import TacProMPMixture
    from tacpromp_torch.synthetic import multimodal_demos
    demos, _, _ = multimodal_demos(8, 3, seed=1)
    kw = dict(num_basis=10, num_steps=50, seed=0)
    gpu = TacProMPMixture(3, **kw).fit([d.to("cuda", dtype) for d in demos])
    cpu = TacProMPMixture(3, **kw).fit([d.to(dtype) for d in demos])
    s = demos[0][-1, :15].to(dtype)
    pg, pc = gpu.condition({"tactile": s.cuda()}), cpu.condition({"tactile": s})
    assert pg.mean.is_cuda and pg.mean.dtype == dtype
    assert int(pg.component) == int(pc.component)
    scale = pc.mean.abs().amax() + 1e-3
    assert float((pg.mean.cpu() - pc.mean).abs().max() / scale) < tol
    assert float((pg.variance.cpu() - pc.variance).abs().max()
                 / (pc.variance.abs().amax() + 1e-12)) < tol * 10
