"""Conditioning latency of one fitted primitive, for comparing two versions of the library back
to back (CPU time, min of repeats, 1 thread; the demos of bench_scale.py):

    git archive a9f391c tacpromp_torch | (mkdir -p /tmp/old && tar -x -C /tmp/old)
    PYTHONPATH=/tmp/old python tests/benchmarks/bench_condition_scale.py 60 300 1 5
    PYTHONPATH=$PWD     python tests/benchmarks/bench_condition_scale.py 60 300 1 5

Arguments: N, channels, components, repeats. Conditions repeatedly on the same layout (the
tactile channels at the last step): ``mean_only_ms``, ``mean_var_ms`` (on a version that keeps a
layout's variances, the warm figure), ``batch16_mean_var_ms`` (16 targets at once).
"""
import sys, time, json
import torch
torch.set_num_threads(1)
from tacpromp_torch import TacProMP, TacProMPMixture

def demos_for(n, channels, steps=200, seed=0):
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0, 1, steps, dtype=torch.float64)
    amp = torch.randn(n, 1, channels, generator=g, dtype=torch.float64)
    freq = 1 + 3 * torch.rand(n, 1, channels, generator=g, dtype=torch.float64)
    return amp * torch.sin(freq * t[None, :, None] * 3) + \
        0.3 * torch.randn(n // 3 + 1, 1, channels, generator=g, dtype=torch.float64).repeat(3, 1, 1)[:n]

def timeit(fn, reps=30, inner=1):
    best = 1e9
    for _ in range(reps):
        t0 = time.process_time()
        for _ in range(inner):
            fn()
        best = min(best, (time.process_time() - t0) / inner)
    return best * 1e3

def main(n, channels, comps, reps):
    tactile = channels - 12
    layout = {"tactile": tactile, "hand": 5, "arm": 7}
    demos = demos_for(n, channels)
    kw = dict(layout=layout, num_basis=50, num_steps=200, orientation=None)
    model = TacProMP(**kw).fit(demos) if comps == 1 else \
        TacProMPMixture(comps, **kw, n_init=1, max_iter=50).fit(demos)
    s = demos[0, -1, :tactile]
    p = model.condition({"tactile": s}); p.variance.sum()
    out = dict(n=n, channels=channels, comps=comps, rank=int(model.factor.shape[1]))
    out["mean_only_ms"] = timeit(lambda: model.condition({"tactile": s}).mean, reps, 5 if channels < 100 else 1)
    out["mean_var_ms"] = timeit(lambda: model.condition({"tactile": s}).variance, reps, 5 if channels < 100 else 1)
    S = demos[:16, -1, :tactile]
    out["batch16_mean_var_ms"] = timeit(lambda: model.condition({"tactile": S}).variance, max(3, reps // 5))
    print(json.dumps(out))

if __name__ == "__main__":
    main(*map(int, sys.argv[1:5]))
