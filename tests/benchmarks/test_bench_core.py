"""pytest-benchmark of the core at the paper's size (N=60, T=200, 27 channels, K=50).

Not part of the default test run (pyproject's addopts ignore tests/benchmarks). Run with::

    python -m pytest tests/benchmarks -p no:cacheprovider --override-ini addopts= \
        --benchmark-columns=min,median,mean,stddev,rounds

No timing is asserted; pytest-benchmark reports the numbers. The side-by-side comparison with
the peer libraries is tests/benchmarks/bench_peers.py (a script).
"""
from __future__ import annotations

import pytest
import torch

pytest.importorskip("pytest_benchmark")
tacpromp_torch = pytest.importorskip("tacpromp_torch")

from bench_peers import LAYOUT, NOISE, N_TACTILE, make_demos  # pytest puts this directory on sys.path

N, T, K = 60, 200, 50


@pytest.fixture(scope="module")
def data():
    demos, held_out = make_demos(N, T, seed=0)
    demos = torch.as_tensor(demos, dtype=torch.float64)
    s_star = torch.as_tensor(held_out[-1, :N_TACTILE], dtype=torch.float64)
    return demos, s_star


def _promp():
    return tacpromp_torch.TacProMP(layout=LAYOUT, noise=NOISE, num_basis=K, num_steps=T,
                                   orientation=None)


@pytest.fixture(scope="module")
def fitted(data):
    model = _promp()
    model.fit(data[0])
    return model


def test_fit(benchmark, data):
    demos, _ = data
    benchmark(lambda: _promp().fit(demos))


def test_condition(benchmark, fitted, data):
    _, s_star = data

    def run():
        post = fitted.condition({"tactile": s_star}, at=-1)
        return post.mean, post.variance

    mean, var = benchmark(run)
    assert mean.shape == (T, 27) and var.shape == (T, 27)
    assert torch.isfinite(mean).all() and (var >= 0).all()


def test_condition_batch1000(benchmark, fitted, data):
    _, s_star = data
    g = torch.Generator().manual_seed(1)
    s = s_star + 0.01 * torch.randn(1000, N_TACTILE, generator=g, dtype=torch.float64)

    def run():
        post = fitted.condition({"tactile": s}, at=-1)
        return post.mean, post.variance

    mean, var = benchmark(run)
    assert mean.shape == (1000, T, 27) and var.shape == (1000, T, 27)


def test_sample(benchmark, fitted):
    out = benchmark(lambda: fitted.sample(100))
    assert out.shape == (100, T, 27)


def test_mixture_fit(benchmark, data):
    demos, _ = data

    def run():
        m = tacpromp_torch.TacProMPMixture(n_components=14, layout=LAYOUT, noise=NOISE,
                                           num_basis=K, num_steps=T, seed=0, orientation=None)
        return m.fit(demos)

    benchmark.pedantic(run, rounds=3, iterations=1, warmup_rounds=1)
