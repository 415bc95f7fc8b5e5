"""Parallel executions: the same results, bit for bit, whatever the number of worker processes."""
import numpy as np
import pytest

pytest.importorskip("pybullet")


def test_executions_do_not_depend_on_the_number_of_workers(trained):
    """The test demos' own motions, shortened to their first 80 steps (one from its start state,
    one from the motion's own first state), executed in this process and in two processes."""
    from tacpromp_app.config import scene_config
    from tacpromp_app.evaluation import execute_all
    from tacpromp_torch import load_dataset
    tmp, cfg, results, _ = trained
    ds = load_dataset(results["test_dataset"])
    assert len(ds.demos) >= 2
    jobs = []
    for k, d in enumerate(ds.demos[:2]):
        a = d.arrays
        jobs.append(dict(arm=a["arm_pose"][:80], hand=a["hand"][:80], arm_kind="pose",
                         seed=int(d.seed),
                         start=(a["arm_joints"][0], a["hand"][0]) if k == 0 else None))
    scene = scene_config(cfg)
    serial = list(execute_all(scene, jobs, workers=1))
    parallel = list(execute_all(scene, jobs, workers=2))
    assert len(serial) == len(parallel) == 2
    for s, p in zip(serial, parallel):
        assert s.grasped == p.grasped and s.failure == p.failure
        for key in ("tactile", "hand", "arm_joints", "arm_pose"):
            np.testing.assert_array_equal(getattr(s, key), getattr(p, key))
        np.testing.assert_array_equal(s.extra["ik_error"], p.extra["ik_error"])
        np.testing.assert_array_equal(s.extra["object_pose"], p.extra["object_pose"])
    # the two jobs are different executions (the comparison above is not of one thing twice)
    assert not np.array_equal(serial[0].arm_joints, serial[1].arm_joints)


def test_worker_counts_are_checked(make_cfg, tmp_path):
    from tacpromp_app.config import ConfigError, validate
    with pytest.raises(ConfigError, match="eval.loocv.workers"):
        validate(make_cfg(tmp_path, "eval.loocv.workers=0"))
    cfg = validate(make_cfg(tmp_path, "data.workers=3"))
    assert cfg.eval.workers == 3 and cfg.eval.loocv.workers == 3    # default: data.workers
