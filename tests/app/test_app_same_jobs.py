"""execute_all runs a job equal to an earlier one once and copies its result (e.g. a moved
scene's tacpromp_context_start and tacpromp_context with eval.start_model=blend)."""
import numpy as np
import torch

from tacpromp_app.evaluation import execute_all, same_job


def _job(seed=3, shift=0.0):
    rng = np.random.default_rng(seed)
    return dict(arm=rng.normal(size=(20, 7)) + shift, hand=rng.normal(size=(20, 5)),
                arm_kind="pose", seed=seed, target="toy", touch_target=None,
                placement={"toy": np.array([0.5, 0.0, 0.1])},
                start=(rng.normal(size=7), rng.normal(size=5)))


def test_same_job_compares_value_for_value():
    a, b = _job(), _job()
    assert a["arm"] is not b["arm"] and same_job(a, b)
    for key, value in (("arm", a["arm"] + np.eye(20, 7) * 1e-15), ("seed", 4), ("target", "mug"),
                       ("placement", {"toy": np.array([0.5, 0.0, 0.2])}),
                       ("start", None), ("touch_target", np.zeros(15)),
                       ("arm", a["arm"].astype(np.float32))):
        other = dict(b, **{key: value})
        assert not same_job(a, other), key
    assert not same_job(dict(a, extra=1), b)                 # a key more
    nan = dict(a, arm=np.full((20, 7), np.nan))
    assert not same_job(nan, dict(nan))                      # a NaN never equals
    assert same_job(torch.ones(3), torch.ones(3)) and not same_job(torch.ones(3), np.ones(3))
    assert not same_job([1, 2], (1, 2)) and not same_job(1, 1.0)


def test_equal_jobs_are_executed_once_in_order(monkeypatch):
    import sim.executor
    calls = []

    def fake_execute(scene, **job):
        calls.append(job)
        return {"arm0": float(job["arm"][0, 0]), "seed": job["seed"]}
    monkeypatch.setattr(sim.executor, "execute", fake_execute)
    jobs = [_job(1), _job(2), _job(1), _job(1, shift=1.0), _job(2)]
    out = list(execute_all(None, jobs, workers=1))
    assert len(calls) == 3                                   # jobs 2 and 4 equal 0 and 1
    assert [c["arm"][0, 0] for c in calls] == [jobs[i]["arm"][0, 0] for i in (0, 1, 3)]
    assert [r["arm0"] for r in out] == [float(j["arm"][0, 0]) for j in jobs]
    assert out[2] == out[0] and out[2] is not out[0]         # a copy, not the same object
    assert out[4] == out[1] and out[3] != out[0]
    assert list(execute_all(None, [], workers=2)) == []


def test_a_blended_row_without_start_joints_executes_from_the_start_pose(compose_cfg, tmp_path,
                                                                        monkeypatch):
    """eval.start_model=blend on test demos that recorded no joints (the start a pose only):
    tacpromp_start executes its posterior mean blended from the demo's start pose (its own
    first state: the executor gets no start), not tacpromp's motion again."""
    import sim.executor
    from sim.executor import ExecutionResult
    from tacpromp_app.config import validate
    from tacpromp_app.console import Console
    from tacpromp_app.evaluation import blend_start, evaluate
    from tests.app.conftest import synthetic_evaluation
    jobs = []

    def fake_execute(scene, arm, hand, **kw):
        jobs.append(dict(kw, arm=arm, hand=hand))
        t = len(arm)
        return ExecutionResult(np.zeros((t, 15)), np.zeros((t, 5)), np.zeros((t, 7)),
                               np.tile(arm[:1], (t, 1)), True, None, {})
    monkeypatch.setattr(sim.executor, "execute", fake_execute)
    demos, labels, test, test_demos, models = synthetic_evaluation()
    cfg = validate(compose_cfg("+exp=hardness", "model.num_steps=30", "progress_bar=false",
                               "eval.workers=1", "eval.rows=[tacpromp,tacpromp_start]"))
    with Console(tmp_path / "eval.log", verbose=False, progress=False) as con:
        evaluate(cfg, models, demos, labels, test, test_demos, con)
    n = len(test_demos)
    assert len(jobs) == 2 * n and all(j["start"] is None for j in jobs)
    model = models["tacpromp"]
    truth = model.preprocess(test_demos)[0]
    for i in range(n):
        plain, blended = jobs[i], jobs[n + i]
        post = model.condition({"tactile": test_demos[i][-1, :15]}, at=-1)
        want = blend_start(post.mean, (truth[i, 0, 20:], truth[i, 0, 15:20]), model.layout,
                           "pose")
        np.testing.assert_allclose(blended["arm"], want[:, 20:].numpy())
        np.testing.assert_allclose(blended["arm"][0, :3], truth[i, 0, 20:23].numpy())
        assert not np.allclose(plain["arm"][0, :3], blended["arm"][0, :3])
