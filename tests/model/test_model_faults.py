"""Bad input is refused at once with one clear ValueError naming the problem, and nothing that
existed before is destroyed: hyper-parameters, half precision, checkpoints,
dataset metadata and records, and publishing datasets."""
from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import threading
from pathlib import Path

import numpy as np
import pytest
import torch

from tacpromp_torch import (Demonstration, ExtrapolationWarning, TacProMP, TacProMPMixture,
                            load_dataset, save_dataset)
from tacpromp_torch.checkpoint import load_checkpoint, load_model, save_model
from tacpromp_torch.data import clean_stale_temporaries
from tacpromp_torch.synthetic import multimodal_demos

SMALL = dict(num_basis=8, num_steps=30)


@pytest.fixture(scope="module")
def demos():
    return multimodal_demos(3, 3, seed=1, length_range=(40, 60))[0]


@pytest.fixture(scope="module")
def fitted(demos):
    return TacProMPMixture(2, **SMALL).fit(demos)


# ---------------------------------------------------------------- hyper-parameters
@pytest.mark.parametrize("kwargs, match", [
    (dict(noise={"tactile": math.inf}), "noise for group 'tactile'"),
    (dict(noise={"tactile": math.nan}), "noise for group 'tactile'"),
    (dict(noise={"hand": -1e-3}), "noise for group 'hand'"),
    (dict(noise={"arm": "abc"}), "noise for group 'arm'"),
    (dict(noise={"arm": True}), "noise for group 'arm'"),
    (dict(noise={"elbow": 1e-3}), "unknown channel group"),
    (dict(noise=[1e-3]), "noise must be a mapping"),
    (dict(layout=[15, 5, 7]), "layout must be a mapping"),
    (dict(basis_width=math.nan), "basis_width"),
    (dict(basis_width=math.inf), "basis_width"),
    (dict(basis_width=0.0), "basis_width"),
    (dict(tol=-1e-6), "tol"),
    (dict(tol=math.nan), "tol"),
    (dict(seed=None), "seed"),
    (dict(seed=1.5), "seed"),
    (dict(seed="3"), "seed"),
    (dict(seed=True), "seed"),
    (dict(seed=-1), "seed"),
    (dict(ridge=math.nan), "ridge"),
    (dict(reg=math.nan), "reg"),
    (dict(reg=0.0), "reg must be > 0"),
    (dict(shrinkage=math.inf), "shrinkage"),
    (dict(n_components=0), "n_components"),
    (dict(n_components=2.0), "n_components"),
    (dict(num_basis=True), "num_basis"),
    (dict(max_rank=0), "max_rank"),
    (dict(covariance="diag"), "covariance must be one of"),
    (dict(init="kmeans"), "init must be one of"),
    (dict(orientation=3), "orientation"),
    (dict(orientation="elbow"), "unknown channel group"),
    (dict(scale_groups="tactile"), "scale_groups"),
])
def test_bad_hyper_parameters_are_refused_at_construction(kwargs, match):
    with pytest.raises(ValueError, match=match):
        TacProMPMixture(**kwargs)


@pytest.mark.parametrize("level", [0.0, 1.0, 2, math.nan])
def test_bad_extrapolation_level_is_refused(fitted, demos, level):
    with pytest.raises(ValueError, match="extrapolation_level"):
        fitted.condition({"tactile": demos[0][-1, :15]}, extrapolation_level=level)


# ---------------------------------------------------------------- half precision
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_demos_are_refused(demos, dtype):
    with pytest.raises(ValueError, match="half precision"):
        TacProMPMixture(2, **SMALL).fit([d.to(dtype) for d in demos])
    with pytest.raises(ValueError, match="half precision"):
        TacProMPMixture(2, **SMALL).fit(torch.stack([d[:40] for d in demos]).to(dtype))


@pytest.mark.parametrize("convert", [lambda m: m.half(), lambda m: m.bfloat16(),
                                     lambda m: m.to(torch.float16)])
def test_half_precision_model_is_refused_and_left_intact(fitted, demos, convert):
    before = {k: v.clone() for k, v in fitted.state_dict().items()}
    with pytest.raises(ValueError, match="half precision"):
        convert(fitted)
    for k, v in fitted.state_dict().items():
        assert v.dtype == torch.float64 and torch.equal(v, before[k]), k
    assert fitted.condition({"tactile": demos[0][-1, :15]}).mean.dtype == torch.float64


# ---------------------------------------------------------------- checkpoints
def _tampered(tmp_path, fitted, change):
    good = save_model(fitted, tmp_path / "good.pt")
    payload = torch.load(good, weights_only=True)
    change(payload)
    bad = tmp_path / "bad.pt"
    torch.save(payload, bad)
    return good, bad


@pytest.mark.parametrize("change, match", [
    (lambda p: p["state_dict"].pop("core"), r"missing keys \['core'\]"),
    (lambda p: p["state_dict"].update(bias=torch.zeros(3)), r"unexpected keys \['bias'\]"),
    (lambda p: p["state_dict"].update(core=p["state_dict"]["core"][:, :-1, :-1]),
     "'core' has shape"),
    (lambda p: p["state_dict"].update(mean=p["state_dict"]["mean"][:, :-1]), "'mean' has shape"),
    (lambda p: p["state_dict"].update(log_weights=torch.zeros(5, dtype=torch.float64)),
     "'log_weights' has shape|components"),
    (lambda p: p["state_dict"].update(offset=torch.zeros(3, dtype=torch.float64)),
     "'offset' has shape"),
    (lambda p: p["state_dict"]["mean"].fill_(math.nan), "'mean' holds NaN"),
    (lambda p: p["state_dict"].update(scale=p["state_dict"]["scale"].long()),
     "'scale' must be a floating-point"),
    (lambda p: p["state_dict"]["core"].mul_(-1), "not positive definite"),
    (lambda p: p["config"].update(n_components=3), "components"),
    (lambda p: p["config"].update(colour="red"), r"unknown key\(s\) \['colour'\]"),
    (lambda p: p["config"].update(noise={"tactile": math.inf}), "invalid model config"),
    (lambda p: p.update(version=99), "unknown checkpoint version"),
    (lambda p: p.update(history="abc"), "history"),
])
def test_bad_checkpoints_are_refused_at_load_naming_the_problem(tmp_path, fitted, change, match):
    good, bad = _tampered(tmp_path, fitted, change)
    with pytest.raises(ValueError, match=match):
        load_checkpoint(bad)
    assert load_model(good).fitted                         # the good one is untouched


def test_checkpoint_of_a_single_primitive_round_trips(tmp_path, demos):
    model = TacProMP(**SMALL).fit(demos)
    back = load_model(save_model(model, tmp_path / "one.pt"))
    assert type(back) is TacProMP
    s = demos[2][-1, :15]
    assert torch.equal(back.condition({"tactile": s}).mean, model.condition({"tactile": s}).mean)


# ---------------------------------------------------------------- dataset records and metadata
def _records(n=3, t=20, label=0):
    g = np.random.default_rng(0)
    quat = np.tile([1.0, 0, 0, 0], (t, 1))
    return [Demonstration({"tactile": g.normal(size=(t, 15)), "hand": g.normal(size=(t, 5)),
                           "arm_pose": np.concatenate([g.normal(size=(t, 3)), quat], 1)},
                          label, i) for i in range(n)]


def _meta_edit(path, edit):
    meta_file = path / "meta.json"
    meta = json.loads(meta_file.read_text())
    meta_file.write_text(json.dumps(edit(meta)))


@pytest.mark.parametrize("edit, match", [
    (lambda m: [m], "holds a JSON list"),
    (lambda m: "tacpromp-dataset", "holds a JSON str"),
    (lambda m: 3, "holds a JSON int"),
    (lambda m: {**m, "version": 2}, "unknown format version 2"),
    (lambda m: {**m, "version": "1"}, "unknown format version '1'"),
    (lambda m: {**m, "quaternion_order": "xyzw"}, "quaternion_order is 'xyzw'"),
    (lambda m: {**m, "count": "3"}, "count must be a non-negative integer"),
    (lambda m: {**m, "count": 5}, "says 5 demos"),
    (lambda m: {**m, "format": "other"}, "format is 'other'"),
    (lambda m: {**m, "num_labels": 0}, "out of range for num_labels=0"),
    (lambda m: {**m, "info": [1]}, "info must be an object"),
])
def test_malformed_metadata_is_refused(tmp_path, edit, match):
    path = save_dataset(tmp_path / "ds", _records())
    _meta_edit(path, edit)
    with pytest.raises(ValueError, match=match):
        load_dataset(path)


def _rewrite_record(path, **arrays):
    f = path / "demos" / "00001.npz"
    with np.load(f) as z:
        content = {k: z[k] for k in z.files}
    content.update(arrays)
    np.savez(f, **content)
    return f


@pytest.mark.parametrize("arrays, match", [
    (dict(tactile=np.array([["a"] * 15] * 20)), "dtype <U1"),
    (dict(tactile=np.zeros((20, 15), dtype=complex)), "dtype complex128"),
    (dict(tactile=np.zeros((20, 15), dtype=bool)), "dtype bool"),
    (dict(tactile=np.zeros((20, 3, 5))), r"shape \(20, 3, 5\)"),
    (dict(tactile=np.full((20, 15), np.inf)), "NaN or inf"),
    (dict(hand=np.zeros((19, 5))), "disagree in length"),
    (dict(label=np.float64(1.5)), "label must be an integer scalar"),
    (dict(label=np.array([1, 2])), "label must be an integer scalar"),
    (dict(label=np.int64(-5)), "label -5 is out of range"),
    (dict(seed=np.array("x")), "seed must be an integer scalar"),
])
def test_records_with_arrays_of_the_wrong_kind_are_refused(tmp_path, arrays, match):
    path = save_dataset(tmp_path / "ds", _records())
    f = _rewrite_record(path, **arrays)
    with pytest.raises(ValueError, match=match) as err:
        load_dataset(path)
    assert str(f) in str(err.value)                       # names the file


def test_label_beyond_declared_num_labels_is_refused(tmp_path):
    path = save_dataset(tmp_path / "ds", _records(label=2))
    _meta_edit(path, lambda m: {**m, "num_labels": 2})
    with pytest.raises(ValueError, match="label 2 is out of range for num_labels=2"):
        load_dataset(path)


@pytest.mark.parametrize("make, match", [
    (lambda r: Demonstration(r.arrays, 1.5, 0), "label must be an integer"),
    (lambda r: Demonstration(r.arrays, -3, 0), "out of range"),
    (lambda r: Demonstration(r.arrays, 0, None), "seed must be an integer"),
    (lambda r: Demonstration({**r.arrays, "tactile": np.full((20, 15), "x")}, 0, 0), "dtype"),
    (lambda r: {"tactile": r.arrays["tactile"]}, "not a Demonstration"),
])
def test_bad_records_are_refused_before_anything_is_written(tmp_path, make, match):
    path = save_dataset(tmp_path / "ds", _records())
    before = sorted(p.name for p in (path / "demos").iterdir())
    with pytest.raises(ValueError, match=match):
        save_dataset(path, _records()[:2] + [make(_records()[2])], overwrite=True)
    assert sorted(p.name for p in (path / "demos").iterdir()) == before
    assert len(load_dataset(path)) == 3
    assert [p.name for p in tmp_path.iterdir()] == ["ds"]          # no temporaries left


# ---------------------------------------------------------------- publishing datasets
def test_a_non_empty_directory_that_is_not_a_dataset_is_refused_and_kept(tmp_path):
    user = tmp_path / "mine"
    user.mkdir()
    (user / "thesis.tex").write_text("years of work")
    for overwrite in (False, True):
        with pytest.raises(FileExistsError, match="not a tacpromp dataset"):
            save_dataset(user, _records(), overwrite=overwrite)
    assert (user / "thesis.tex").read_text() == "years of work"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine"]


def test_a_file_in_the_way_is_refused_and_kept(tmp_path):
    f = tmp_path / "ds"
    f.write_text("keep me")
    with pytest.raises(FileExistsError, match="not a directory"):
        save_dataset(f, _records(), overwrite=True)
    assert f.read_text() == "keep me"


def test_replacing_a_dataset_needs_overwrite_and_then_replaces_it_whole(tmp_path):
    path = save_dataset(tmp_path / "ds", _records(3))
    with pytest.raises(FileExistsError, match="overwrite=True"):
        save_dataset(path, _records(2))
    assert len(load_dataset(path)) == 3
    save_dataset(path, _records(2), overwrite=True)
    assert len(load_dataset(path)) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_a_dataset_holding_a_users_files_is_not_replaced(tmp_path):
    path = save_dataset(tmp_path / "ds", _records(3))
    (path / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="notes.txt"):
        save_dataset(path, _records(2), overwrite=True)
    assert (path / "notes.txt").read_text() == "mine" and len(load_dataset(path)) == 3


def test_an_empty_directory_is_used(tmp_path):
    (tmp_path / "ds").mkdir()
    assert len(load_dataset(save_dataset(tmp_path / "ds", _records(2)))) == 2


@pytest.mark.parametrize("umask, mode", [(0o022, 0o755), (0o027, 0o750)])
def test_dataset_folders_follow_the_umask(tmp_path, umask, mode):
    old = os.umask(umask)
    try:
        path = save_dataset(tmp_path / "a" / "ds", _records(1))
    finally:
        os.umask(old)
    for p in (tmp_path / "a", path, path / "demos"):
        assert p.stat().st_mode & 0o777 == mode, p


def test_an_interrupted_save_leaves_no_temporary_and_the_old_dataset(tmp_path, monkeypatch):
    path = save_dataset(tmp_path / "ds", _records(3))
    calls = []

    def dying_savez(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return np_savez(*args, **kwargs)

    np_savez = np.savez
    monkeypatch.setattr(np, "savez", dying_savez)
    with pytest.raises(KeyboardInterrupt):
        save_dataset(path, _records(2), overwrite=True)
    monkeypatch.undo()
    assert len(load_dataset(path)) == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_temporaries_of_killed_writers_are_cleaned_and_nothing_else(tmp_path):
    path = save_dataset(tmp_path / "ds", _records(1))
    dead = 2 ** 22 + 12345                                 # beyond pid_max: no such process
    stale = [tmp_path / f".ds.tmp-{dead}-0a1b", tmp_path / f".ds.old-{dead}-0a1c"]
    for s in stale:
        (s / "demos").mkdir(parents=True)
    live = tmp_path / f".ds.tmp-{os.getpid()}-ffff"        # this process: still writing
    live.mkdir()
    user = [tmp_path / ".ds.notes", tmp_path / ".ds.tmp-notes"]
    for u in user:
        u.write_text("mine")
    save_dataset(path, _records(2), overwrite=True)
    assert not any(s.exists() for s in stale)
    assert live.exists() and all(u.read_text() == "mine" for u in user)
    assert clean_stale_temporaries(path) == []


def test_a_killed_writer_process_leaves_nothing_for_ever(tmp_path):
    """SIGKILL in the middle of writing: the temporary stays until the next save cleans it."""
    import signal
    import subprocess
    import sys
    script = (
        "import numpy as np, os, signal, sys\n"
        "sys.path.insert(0, %r)\n"
        "from tacpromp_torch import Demonstration, save_dataset\n"
        "real = np.savez\n"
        "def savez(*a, **k):\n"
        "    real(*a, **k); os.kill(os.getpid(), signal.SIGKILL)\n"
        "np.savez = savez\n"
        "r = Demonstration({'tactile': np.zeros((5, 15))}, 0, 0)\n"
        "save_dataset(%r, [r, r])\n") % (str(Path(__file__).parents[2]), str(tmp_path / "ds"))
    proc = subprocess.run([sys.executable, "-c", script])
    assert proc.returncode == -signal.SIGKILL
    left = [p.name for p in tmp_path.iterdir()]
    assert len(left) == 1 and left[0].startswith(".ds.tmp-")          # the killed one's
    save_dataset(tmp_path / "ds", _records(2))
    assert [p.name for p in tmp_path.iterdir()] == ["ds"]


def _writer(path, n, overwrite, queue):
    try:
        save_dataset(path, _records(n), overwrite=overwrite)
        queue.put(("ok", n))
    except FileExistsError as e:
        queue.put(("refused", str(e)))


def test_two_concurrent_writers_one_wins_whole(tmp_path):
    ctx = mp.get_context("fork")
    for overwrite in (False, True):
        path = tmp_path / f"ds-{overwrite}"
        queue = ctx.Queue()
        procs = [ctx.Process(target=_writer, args=(path, n, overwrite, queue)) for n in (2, 3)]
        for p in procs:
            p.start()
        for p in procs:
            p.join(60)
        results = [queue.get(timeout=5) for _ in procs]
        ok = [n for status, n in results if status == "ok"]
        if not overwrite:
            assert len(ok) == 1, results           # the other is told a dataset appeared
        assert len(load_dataset(path)) in ok
        assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(
            f".{path.name}.")) == []


def test_a_reader_never_sees_a_half_dataset_while_it_is_replaced(tmp_path):
    path = save_dataset(tmp_path / "ds", _records(2))
    seen, errors, stop = [], [], threading.Event()

    def read():
        while not stop.is_set():
            try:
                seen.append(len(load_dataset(path)))
            except Exception as e:  # noqa: BLE001 - any failure is a finding
                errors.append(repr(e))

    reader = threading.Thread(target=read)
    reader.start()
    try:
        for i in range(15):
            save_dataset(path, _records(2 + i % 3), overwrite=True)
    finally:
        stop.set()
        reader.join()
    assert not errors, errors[:3]
    assert seen and set(seen) <= {2, 3, 4}


# ---------------------------------------------------------------- extrapolation
def test_a_target_far_outside_training_is_flagged_and_warned(fitted, demos):
    far = demos[0][-1, :15] * 100
    with pytest.warns(ExtrapolationWarning, match="far outside the training data"):
        post = fitted.condition({"tactile": far})
    assert bool(post.extrapolating) and float(post.mahalanobis) > post.extrapolation_threshold
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        near = fitted.condition({"tactile": torch.stack([d[-1, :15] for d in demos])})
    assert not bool(near.extrapolating.any())
    assert bool((near.mahalanobis < near.extrapolation_threshold).all())
