"""Every bad input to ``train.py`` / ``infer.py`` is refused with one line ``error: ...`` on stderr,
exit status 2, no traceback, and nothing an earlier run left in the run directory is lost; a run
killed at any stage resumes to the results of an uninterrupted run."""
from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from tacpromp_torch import Demonstration, save_dataset
from tacpromp_torch.synthetic import multimodal_demos

ROOT = Path(__file__).resolve().parents[2]
SMALL = ["model.num_basis=8", "model.num_steps=30", "model.n_init=1", "model.n_components=3",
         "eval.loocv.max_components=2", "eval.figures=false", "progress_bar=false"]
# EM to max_iter (no early stop), so a fit has iterations to be killed between
LONG_FIT = ["model.tol=0", "model.max_iter=5"]
LOGS = ("train.log", "infer.log")

# a Lightning callback that kills the process (no cleanup, as SIGKILL) at one point of one fit
KILLER = '''
import os
from lightning.pytorch.callbacks import Callback

class KillAt(Callback):
    def __init__(self, fit, epoch=None):
        self.fit, self.epoch = fit, epoch

    def on_train_epoch_start(self, trainer, pl_module):
        if trainer.logger.version == self.fit and trainer.current_epoch == self.epoch:
            os._exit(137)

    def on_train_end(self, trainer, pl_module):
        if trainer.logger.version == self.fit and self.epoch is None:
            os._exit(137)
'''


def write_demos(path: Path, n_per_mode: int, seed: int, tactile_factor: float = 1.0) -> Path:
    demos, labels, _ = multimodal_demos(n_per_mode, 3, seed=seed)
    records = []
    for d, lab in zip(demos, labels):
        arrays = {"tactile": tactile_factor * d[:, :15].numpy(), "hand": d[:, 15:20].numpy(),
                  "arm_pose": d[:, 20:].numpy()}
        records.append(Demonstration(arrays, int(lab), 0))
    save_dataset(path, records)
    return path


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """(train, test) synthetic datasets of three modes."""
    tmp = tmp_path_factory.mktemp("fault-data")
    return write_demos(tmp / "train", 5, 0), write_demos(tmp / "test", 1, 9)


def train_cmd(data, run: Path, *extra: str) -> list[str]:
    # Hydra's own records (.hydra/) go to a directory of their own, next to the run
    return [sys.executable, str(ROOT / "train.py"), f"data.path={data[0]}",
            f"data.test_path={data[1]}", f"run_dir={run}", f"hydra.run.dir={run}-hydra", *SMALL,
            *extra]


def run(cmd: list[str], cwd: Path, env: dict | None = None) -> subprocess.CompletedProcess:
    import os
    return subprocess.run(cmd, capture_output=True, text=True, cwd=cwd, timeout=600,
                          env={**os.environ, **(env or {})})


@pytest.fixture(scope="module")
def done(data, tmp_path_factory):
    """A finished run directory (the 'earlier output' every refusal must leave alone)."""
    tmp = tmp_path_factory.mktemp("fault-run")
    proc = run(train_cmd(data, tmp / "run", *LONG_FIT), tmp)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return tmp / "run"


def snapshot(run_dir: Path) -> dict[str, bytes]:
    return {str(p.relative_to(run_dir)): p.read_bytes() for p in sorted(run_dir.rglob("*"))
            if p.is_file()}


def assert_kept(before: dict[str, bytes], run_dir: Path) -> None:
    """Every file of ``before`` is still there, unchanged (a log may have grown at its end)."""
    for rel, content in before.items():
        path = run_dir / rel
        assert path.is_file(), f"{rel} was deleted"
        now = path.read_bytes()
        if Path(rel).name in LOGS:
            assert now.startswith(content), f"{rel} was rewritten"
        else:
            assert now == content, f"{rel} was changed"


def assert_refused(proc: subprocess.CompletedProcess, *words: str) -> str:
    """Exit status 2, exactly one line on stderr, ``error: ...`` naming ``words``, no traceback."""
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-3000:])
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("error: "), lines[0]
    assert "Traceback" not in proc.stdout + proc.stderr
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


@pytest.fixture
def earlier(done, tmp_path):
    """A copy of the finished run and its snapshot: (run_dir, snapshot)."""
    run_dir = tmp_path / "run"
    shutil.copytree(done, run_dir)
    return run_dir, snapshot(run_dir)


# ------------------------------------------------------------------ train.py: refused inputs
@pytest.mark.parametrize("override, words", [
    ("model.num_basis=9", ["model.num_basis (8 -> 9)"]),
    ("seed=1", ["seed (0 -> 1)", "model.seed (0 -> 1)"]),
    # the default run keeps two (each is a train.py process); the rest run with -m slow
    pytest.param("model.covariance=full", ["model.covariance"], marks=pytest.mark.slow),
    pytest.param("data.arm=joints", ["data.arm"], marks=pytest.mark.slow),
    pytest.param("data.batch_size=4", ["data.batch_size"], marks=pytest.mark.slow),
])
def test_resume_with_another_config_is_refused_naming_the_keys(data, earlier, override, words):
    run_dir, before = earlier
    proc = run(train_cmd(data, run_dir, *LONG_FIT, "resume=true", override), run_dir.parent)
    line = assert_refused(proc, "resume=true", *words)
    assert "config.yaml" in line
    assert_kept(before, run_dir)


def test_resume_with_other_data_is_refused_naming_data_path(data, earlier, tmp_path):
    run_dir, before = earlier
    other = write_demos(tmp_path / "other", 5, 3)
    cmd = train_cmd(data, run_dir, *LONG_FIT, "resume=true") + [f"data.path={other}"]
    assert_refused(run(cmd, tmp_path), "data.path")
    assert_kept(before, run_dir)


def test_resume_refuses_a_checkpoint_of_another_config_even_with_a_matching_config_yaml(
        data, earlier, tmp_path):
    """A fresh run killed before its fits leaves its config.yaml beside the older checkpoints."""
    run_dir, before = earlier
    (run_dir / "config.yaml").write_text(
        (run_dir / "config.yaml").read_text().replace("num_basis: 8", "num_basis: 9"))
    before = snapshot(run_dir)
    cmd = train_cmd(data, run_dir, *LONG_FIT, "resume=true", "model.num_basis=9")
    assert_refused(run(cmd, tmp_path), "tacpromp.ckpt", "model.num_basis (8 -> 9)")
    assert_kept(before, run_dir)


def bad_dataset(tmp: Path, kind: str) -> Path:
    if kind == "meta_list":                       # valid JSON of the wrong type
        path = write_demos(tmp / "bad", 2, 0)
        (path / "meta.json").write_text("[1, 2, 3]")
    elif kind == "meta_count":                    # a count that is not a number
        path = write_demos(tmp / "bad", 2, 0)
        meta = json.loads((path / "meta.json").read_text())
        meta["count"] = "many"
        (path / "meta.json").write_text(json.dumps(meta))
    elif kind in ("string_array", "wrong_width"):   # arrays of the wrong kind in a demo file
        path = write_demos(tmp / "bad", 2, 0)
        demo = sorted((path / "demos").glob("*.npz"))[0]
        with np.load(demo) as z:
            arrays = dict(z)
        t = len(arrays["tactile"])
        arrays["tactile"] = (np.array([["a"] * 15] * t) if kind == "string_array"
                             else np.zeros((t, 4)))
        np.savez(demo, **arrays)
    elif kind == "not_a_zip":
        path = write_demos(tmp / "bad", 2, 0)
        sorted((path / "demos").glob("*.npz"))[0].write_bytes(b"garbage")
    else:
        raise ValueError(kind)
    return path


@pytest.mark.parametrize("kind", ["meta_list", "not_a_zip",   # the default run keeps two
                                  *(pytest.param(k, marks=pytest.mark.slow)
                                    for k in ("meta_count", "string_array", "wrong_width"))])
def test_a_malformed_dataset_is_one_line(data, earlier, tmp_path, kind):
    run_dir, before = earlier
    bad = bad_dataset(tmp_path, kind)
    cmd = train_cmd(data, run_dir) + [f"data.path={bad}"]
    assert_refused(run(cmd, tmp_path), str(bad))
    assert_kept(before, run_dir)


@pytest.mark.parametrize("override, words", [
    ("+model.foo=1", ["model.foo", "not a key"]),
    ("callbacks.model_checkpoint.every_n_epochs=0", ["callbacks.model_checkpoint",
                                                     "every_n_epochs"]),
    # the same checks in-process, every value: tests/app/test_app_config.py; as a command, -m slow
    pytest.param("threads=0", ["threads"], marks=pytest.mark.slow),
    pytest.param("seed=abc", ["seed"], marks=pytest.mark.slow),
    pytest.param("data.batch_size=0", ["data.batch_size"], marks=pytest.mark.slow),
    pytest.param("model.noise.tactile=inf", ["noise"], marks=pytest.mark.slow),
    pytest.param("model.num_basis=0", ["model.num_basis"], marks=pytest.mark.slow),
])
def test_a_bad_value_is_one_line_naming_its_key(data, earlier, override, words):
    run_dir, before = earlier
    assert_refused(run(train_cmd(data, run_dir, override), run_dir.parent), *words)
    assert_kept(before, run_dir)


def test_a_missing_data_path_is_one_line(data, earlier, tmp_path):
    run_dir, before = earlier
    cmd = train_cmd(data, run_dir) + [f"data.path={tmp_path / 'nowhere'}"]
    assert_refused(run(cmd, tmp_path), "data.path", "no dataset directory")
    assert_kept(before, run_dir)


def test_a_missing_test_path_is_refused_before_any_work(data, tmp_path):
    fresh = tmp_path / "fresh"
    cmd = train_cmd(data, fresh) + [f"data.test_path={tmp_path / 'nowhere'}"]
    assert_refused(run(cmd, tmp_path), "data.test_path", "no dataset directory")
    assert not fresh.exists()          # no LOOCV, no fit, no checkpoint: nothing written


# ------------------------------------------------------------------ resume from any kill point
def outcome(run_dir: Path) -> tuple[dict, dict]:
    """(results.json without timings, {model: (state_dict, history)}) of a run."""
    from tacpromp_torch.checkpoint import load_checkpoint
    results = json.loads((run_dir / "results.json").read_text())
    results.pop("timings_s")
    models = {}
    for name in ("tacpromp", "promp"):
        model = load_checkpoint(run_dir / f"{name}.ckpt")[0]
        models[name] = (model.state_dict(), model.history_)
    return results, models


def assert_same_outcome(a: Path, b: Path) -> None:
    ra, ma = outcome(a)
    rb, mb = outcome(b)
    assert ra == rb
    for name in ma:
        assert ma[name][1] == mb[name][1], name
        assert ma[name][0].keys() == mb[name][0].keys()
        for k in ma[name][0]:
            assert torch.equal(ma[name][0][k], mb[name][0][k]), (name, k)


def kill_run(data, run_dir: Path, tmp: Path, **kill) -> None:
    """A run killed (os._exit in a Lightning hook) at ``kill`` (fit=, epoch=)."""
    (tmp / "killer.py").write_text(KILLER)
    args = ["+callbacks.kill._target_=killer.KillAt", f"+callbacks.kill.fit={kill['fit']}"]
    if kill.get("epoch") is not None:
        args.append(f"+callbacks.kill.epoch={kill['epoch']}")
    proc = run(train_cmd(data, run_dir, *LONG_FIT, *args), tmp, env={"PYTHONPATH": str(tmp)})
    assert proc.returncode == 137, proc.stderr[-3000:]


@pytest.mark.parametrize("fit, epoch", [
    ("tacpromp", 2),        # during the mixture's EM: last.ckpt of iteration 2
    ("promp", 0),           # tacpromp.ckpt written, the single primitive's EM begun
    # after the mixture's last.ckpt, before tacpromp.ckpt; after promp's, before promp.ckpt
    pytest.param("tacpromp", None, marks=pytest.mark.slow),
    pytest.param("promp", None, marks=pytest.mark.slow),
])
def test_a_run_killed_during_a_fit_resumes_to_the_uninterrupted_result(data, done, tmp_path,
                                                                       fit, epoch):
    run_dir = tmp_path / "run"
    kill_run(data, run_dir, tmp_path, fit=fit, epoch=epoch)
    last = run_dir / "checkpoints" / f"em-{fit}" / "last.ckpt"
    assert last.is_file() == (epoch != 0)       # nothing saved before the first iteration
    assert not (run_dir / f"{fit}.ckpt").exists() and not (run_dir / "results.json").exists()
    proc = run(train_cmd(data, run_dir, *LONG_FIT, "resume=true"), tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    if epoch != 0:
        assert f"resumed from checkpoints/em-{fit}/last.ckpt" in proc.stdout
    assert_same_outcome(done, run_dir)
    again = run(train_cmd(data, run_dir, *LONG_FIT, "resume=true"), tmp_path)   # and again
    assert again.returncode == 0, again.stderr[-3000:]
    assert_same_outcome(done, run_dir)


@pytest.mark.parametrize("stage", ["torn_last_ckpt",
                                   pytest.param("before_fits", marks=pytest.mark.slow),
                                   pytest.param("before_results", marks=pytest.mark.slow)])
def test_a_run_killed_outside_the_fits_resumes_to_the_uninterrupted_result(data, done, tmp_path,
                                                                           stage):
    """The files as a kill would leave them: after the data stage (config.yaml and the log), a
    last.ckpt cut off while it was written (no tacpromp.ckpt yet), or both models saved and no
    results."""
    run_dir = tmp_path / "run"
    shutil.copytree(done, run_dir)
    if stage == "before_fits":
        for p in list(run_dir.iterdir()):
            if p.name not in ("config.yaml", "train.log"):
                shutil.rmtree(p) if p.is_dir() else p.unlink()
    elif stage == "torn_last_ckpt":
        for p in ("tacpromp.ckpt", "promp.ckpt", "results.json", "results.md"):
            (run_dir / p).unlink()
        shutil.rmtree(run_dir / "checkpoints" / "em-promp")
        last = run_dir / "checkpoints" / "em-tacpromp" / "last.ckpt"
        last.write_bytes(last.read_bytes()[:last.stat().st_size // 2])
    else:
        (run_dir / "results.json").unlink()
        (run_dir / "results.md").unlink()
    proc = run(train_cmd(data, run_dir, *LONG_FIT, "resume=true"), tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    if stage == "torn_last_ckpt":
        assert "last.ckpt unreadable, fitted anew" in proc.stdout
    assert_same_outcome(done, run_dir)


def test_a_checkpoint_is_written_after_every_em_iteration(data, tmp_path):
    """Killed at the start of iteration k, the run dir holds the state after iteration k - 1."""
    seen = []
    for epoch in (1, 3):
        run_dir = tmp_path / f"run{epoch}"
        kill_run(data, run_dir, tmp_path, fit="tacpromp", epoch=epoch)
        ckpt = torch.load(run_dir / "checkpoints" / "em-tacpromp" / "last.ckpt",
                          weights_only=False, map_location="cpu")
        seen.append(ckpt["epoch"])
    assert seen == [0, 2]


# ------------------------------------------------------------------ infer.py
def infer_cmd(data, *extra: str) -> list[str]:
    return [sys.executable, str(ROOT / "infer.py"), f"data.path={data[0]}",
            f"data.test_path={data[1]}", "progress_bar=false", *extra]


def test_infer_without_a_checkpoint_is_one_line(data, tmp_path):
    assert_refused(run(infer_cmd(data), tmp_path), "checkpoint")


def broken_checkpoint(src: Path, dst: Path, kind: str) -> Path:
    payload = torch.load(src, weights_only=True)
    state = payload["state_dict"]
    if kind == "missing":
        del state["core"]
    elif kind == "extra":
        state["bogus"] = torch.zeros(3)
    elif kind == "shape":
        state["mean"] = state["mean"][:, :-5]
    elif kind == "truncated":
        dst.write_bytes(src.read_bytes()[:1000])
        return dst
    torch.save(payload, dst)
    return dst


@pytest.mark.parametrize("kind, words", [
    ("missing", ["core"]), ("truncated", ["corrupt"]),
    # in-process, these and more: tests/model/test_model_faults.py; as a command, -m slow
    pytest.param("extra", ["bogus"], marks=pytest.mark.slow),
    pytest.param("shape", ["mean", "shape"], marks=pytest.mark.slow),
])
def test_infer_with_a_broken_checkpoint_is_one_line(data, earlier, tmp_path, kind, words):
    run_dir, before = earlier
    ckpt = broken_checkpoint(run_dir / "tacpromp.ckpt", run_dir / f"{kind}.ckpt", kind)
    before = snapshot(run_dir)
    proc = run(infer_cmd(data, f"checkpoint={ckpt}"), tmp_path)
    assert_refused(proc, str(ckpt), *words)
    assert_kept(before, run_dir)
    assert not (run_dir / f"infer-{kind}-0").exists()


def test_infer_with_a_missing_target_dataset_keeps_the_earlier_inference(data, earlier, tmp_path):
    run_dir, _ = earlier
    ckpt = run_dir / "tacpromp.ckpt"
    ok = run(infer_cmd(data, f"checkpoint={ckpt}"), tmp_path)
    assert ok.returncode == 0, ok.stderr[-3000:]
    before = snapshot(run_dir)
    for extra in ([f"target.dataset={tmp_path / 'nowhere'}"], ["target.index=99"],
                  [f"data.test_path={tmp_path / 'nowhere'}"]):
        assert_refused(run(infer_cmd(data, f"checkpoint={ckpt}", *extra), tmp_path))
        assert_kept(before, run_dir)


def test_a_target_outside_the_training_data_is_a_warning_and_counted(data, earlier, tmp_path):
    run_dir, _ = earlier
    far = write_demos(tmp_path / "far", 1, 9, tactile_factor=100.0)
    proc = run(infer_cmd(data, f"checkpoint={run_dir / 'tacpromp.ckpt'}",
                         f"target.dataset={far}", f"run_dir={tmp_path / 'inf'}"), tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert any(line.startswith("warning: the desired tactile response lies far outside")
               for line in proc.stdout.splitlines()), proc.stdout
    with np.load(tmp_path / "inf" / "inferred.npz") as z:
        assert bool(z["extrapolating"]) and float(z["mahalanobis"]) > 100
    near = run(infer_cmd(data, f"checkpoint={run_dir / 'tacpromp.ckpt'}",
                         f"run_dir={tmp_path / 'inf2'}"), tmp_path)
    assert near.returncode == 0 and "warning" not in near.stdout
    proc = run(train_cmd(data, tmp_path / "far-run") + [f"data.test_path={far}"], tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "| targets outside the training data (extrapolated) | | 3/3 | 3/3 |" in \
        (tmp_path / "far-run" / "results.md").read_text()
    assert "warning: test targets outside the training data" in proc.stdout
    assert "| targets outside the training data (extrapolated) | | 0/3 | 0/3 |" in \
        (run_dir / "results.md").read_text()


# ------------------------------------------------------------------ every execution is scored
def test_an_execution_refused_before_its_first_step_is_scored_as_standing_still(
        compose_cfg, tmp_path, monkeypatch):
    """A motion the executor refuses at step 0 (no rows) gets every measure, equal to those of a
    robot that stood at its home posture, hand open, touching nothing, for the whole motion;
    it is in the 'every execution' rows, counted as a failure that never moved."""
    import sim.executor
    from sim.executor import ExecutionResult
    from sim.kinematics import forward_kinematics
    from sim.robot import ARM_HOME
    from tacpromp_app.config import validate
    from tacpromp_app.console import Console
    from tacpromp_app.evaluation import evaluate, score_execution
    from tests.app.conftest import synthetic_evaluation

    def standing(t: int, failure=None) -> ExecutionResult:
        q = np.tile(ARM_HOME, (t, 1))
        pose = forward_kinematics(torch.as_tensor(q)).numpy()
        return ExecutionResult(np.zeros((t, 15)), np.zeros((t, 5)), q, pose, failure is None,
                               failure, {})

    never = ExecutionResult(np.zeros((0, 15)), np.zeros((0, 5)), np.zeros((0, 7)),
                            np.zeros((0, 7)), False, "unreachable pose at step 0", {})
    demos, labels, test, test_demos, models = synthetic_evaluation()
    layout = models["tacpromp"].layout
    truth = models["tacpromp"].preprocess(test_demos)[0]
    s_star = test_demos[0][-1, :15]
    refused = score_execution("pose", truth[0], s_star, never, layout)
    stood = score_execution("pose", truth[0], s_star, standing(30), layout)
    assert refused["executed_steps"] == 0 and refused["failure"] == "unreachable pose at step 0"
    for m in ("arm_position_cm", "arm_orientation", "arm_orientation_geodesic_rad", "hand_rad",
              "tactile_N", "tactile_sq_N2", "arm_position_cm_traj", "hand_rad_traj"):
        assert refused[m] == pytest.approx(stood[m], rel=1e-12), m
    assert refused["tactile_N"] == pytest.approx(float(s_star.norm()) / 1000)
    assert refused["tactile_sq_N2"] == pytest.approx(refused["tactile_N"] ** 2)

    calls = []

    def fake_execute(scene, arm, hand, **kw):
        calls.append(len(arm))
        return never if len(calls) % 2 else standing(len(arm))
    monkeypatch.setattr(sim.executor, "execute", fake_execute)
    cfg = validate(compose_cfg("+exp=hardness", "model.num_steps=30", "progress_bar=false"))
    with Console(tmp_path / "eval.log", verbose=True, progress=False) as con:
        ev = evaluate(cfg, models, demos, labels, test, test_demos, con)
    n = len(test_demos)
    for name in models:
        entry = ev["table"][name]
        rows = [r for r in ev["per_demo"] if r["model"] == name]
        failed = [r for r in rows if r["failure"]]
        assert entry["n_test"] == n and entry["failures"] == len(failed) == entry["not_moved"] > 0
        every = [r["arm_position_cm"] for r in rows]
        assert len(every) == n
        assert entry["all"]["arm_position_cm"][0] == pytest.approx(float(np.mean(every)))
        ok = [r["arm_position_cm"] for r in rows if not r["failure"]]
        assert entry["arm_position_cm"][0] == pytest.approx(float(np.mean(ok)))
    from tacpromp_app.report import results_markdown
    md = results_markdown({"experiment": "x", "n_components": 3, "n_components_rule": "given",
                           "table": ev["table"], "per_demo": ev["per_demo"], "scored": ev["scored"],
                           "paper": None, "loocv": {"n_components": []}})
    assert "refused before the first step" in md and "min over q, -q" in md
    assert "as printed, squared | N^2" in md and "eq. (11), norm | N" in md
