"""Demonstration datasets on disk: one record per demonstration, written atomically.

Format (version 1), a directory::

    my_dataset/
        meta.json            {"format": "tacpromp-dataset", "version": 1, "count": N,
                              "units": {...}, "quaternion_order": "wxyz", "info": {...}}
        demos/00000.npz      one record per demonstration (numpy .npz, no pickle)
        demos/00001.npz
        ...

Each record holds arrays whose first axis is time (lengths may differ between records):

    tactile     (T, 15)  fingertip forces [mN], 5 fingertips x (x, y, z) in the fingertip frame
    hand        (T, 5)   actuator angles [rad]: thumb flexion, thumb abduction, index flexion,
                         middle flexion, ring+little flexion
    arm_pose    (T, 7)   flange pose: position [m] then unit quaternion (w, x, y, z)
    arm_joints  (T, 7)   Panda joint angles [rad] (optional if arm_pose is given)
    time        (T,)     seconds (optional)

Static per-demonstration context (e.g. an object's measured planar pose x [m], y [m], yaw [rad])
is stored as a (T, c) array holding the same row at every step, named in ``meta.json`` by
``info.context.groups`` ({group: array name}); :meth:`DemoDataset.context` reads it as the
``context=`` of ``TacProMPMixture.fit``.

and optional integer scalars ``label`` (interaction index >= 0, -1 for none; for evaluation only,
never for training) and ``seed``. Any other real-valued array of shape (T, c) may be added and
selected through ``sources``; a user recording on a real robot writes the same files (see
:func:`save_dataset`). ``meta.json`` may declare ``"num_labels"``: labels are then < num_labels.

Reading refuses, with one message naming the file and the problem: a ``meta.json`` that is not a
JSON object, another ``format``, a ``version`` other than 1, a ``quaternion_order`` other than
``"wxyz"``, a ``count`` that disagrees with the records, records whose arrays are not real numbers
of shape (T,) or (T, c), and labels that are not integers in range.

Writing (:func:`save_dataset`) never deletes what it did not write: it refuses a non-empty
directory that is not a dataset, replaces a dataset only with ``overwrite=True``, builds the new
dataset in a temporary sibling directory and publishes it with one atomic rename (an exchange when
it replaces one), so a reader sees the old or the new dataset, never a half one, and of two
concurrent writers one wins whole. Temporaries left by a killed writer are removed by the next
save to the same place.
"""
from __future__ import annotations

import ctypes
import errno
import json
import os
import secrets
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import torch

FORMAT = "tacpromp-dataset"
VERSION = 1
DEFAULT_SOURCES = {"tactile": "tactile", "hand": "hand", "arm": "arm_pose"}
UNITS = {"tactile": "mN", "hand": "rad", "arm_pose": "m, quaternion wxyz", "arm_joints": "rad",
         "time": "s"}


@dataclass
class Demonstration:
    """One recorded demonstration: named (T, c) arrays plus optional label and seed."""

    arrays: dict[str, np.ndarray]
    label: int = -1
    seed: int = -1

    def __len__(self) -> int:
        return len(next(iter(self.arrays.values())))


@dataclass
class DemoDataset:
    """Demonstrations loaded from disk (see the module docstring for the format)."""

    demos: list[Demonstration]
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.demos)

    @property
    def labels(self) -> torch.Tensor:
        return torch.tensor([d.label for d in self.demos], dtype=torch.long)

    def context(self, groups: Mapping[str, str] | None = None,
                dtype: torch.dtype = torch.float64) -> dict[str, torch.Tensor]:
        """Static context {group: (N, c)} of every demo, for ``model.fit(..., context=...)``.

        ``groups`` maps context groups to array names; default ``info.context.groups`` of
        ``meta.json``. Each array is (T, c) with the same row at every step (or (T,): c = 1);
        one that changes over time is refused (context is static).
        """
        if groups is None:
            info = self.meta.get("info", {}) if isinstance(self.meta, dict) else {}
            ctx = info.get("context", {}) if isinstance(info, dict) else {}
            groups = ctx.get("groups") if isinstance(ctx, dict) else None
            if not groups:
                raise ValueError("the dataset declares no context (meta.json info.context."
                                 "groups); pass groups={group: array name}")
        if not isinstance(groups, Mapping) or not all(isinstance(k, str) and isinstance(v, str)
                                                      for k, v in groups.items()):
            raise ValueError(f"context groups must map group names to array names, got "
                             f"{groups!r}")
        out = {}
        for group, name in groups.items():
            rows = []
            for i, demo in enumerate(self.demos):
                if name not in demo.arrays:
                    raise ValueError(f"demo {i} has no context array {name!r} for group "
                                     f"{group!r}; it has {sorted(demo.arrays)}")
                a = np.asarray(demo.arrays[name], dtype=np.float64)
                a = a[:, None] if a.ndim == 1 else a
                if not np.array_equal(a, np.broadcast_to(a[:1], a.shape)):
                    raise ValueError(f"demo {i}: context array {name!r} changes over time; "
                                     f"context must be static (the same row at every step)")
                rows.append(a[0])
            sizes = {r.shape[0] for r in rows}
            if len(sizes) != 1:
                raise ValueError(f"context array {name!r} has different sizes {sorted(sizes)} "
                                 f"across demos")
            out[group] = torch.as_tensor(np.stack(rows), dtype=dtype)
        return out

    def trajectories(self, layout: Mapping[str, int],
                     sources: Mapping[str, str] | None = None,
                     dtype: torch.dtype = torch.float64) -> list[torch.Tensor]:
        """Stack the arrays named by ``sources`` (group -> array name) in ``layout`` order.

        Returns a list of (T_i, sum(layout.values())) tensors, ready for ``model.fit``.
        """
        sources = {**DEFAULT_SOURCES, **(sources or {})}
        out = []
        for i, demo in enumerate(self.demos):
            parts = []
            for group, size in layout.items():
                name = sources.get(group, group)
                if name not in demo.arrays:
                    raise ValueError(f"demo {i} has no array {name!r} for channel group {group!r}; "
                                     f"it has {sorted(demo.arrays)}")
                a = demo.arrays[name]
                if a.ndim != 2 or a.shape[1] != size:
                    raise ValueError(f"demo {i}: array {name!r} has shape {a.shape}, the layout "
                                     f"wants (T, {size}) for group {group!r}")
                parts.append(a)
            out.append(torch.as_tensor(np.concatenate(parts, axis=1), dtype=dtype))
        return out


def _check_record(i: int, demo: Demonstration, where: str = "") -> None:
    """Arrays of real numbers, (T,) or (T, c), of one length, finite; an integer label."""
    name = where or f"demo {i}"
    if not isinstance(demo.arrays, Mapping) or not demo.arrays:
        raise ValueError(f"{name}: holds no arrays")
    for k, v in demo.arrays.items():
        v = np.asarray(v) if not isinstance(v, np.ndarray) else v
        if v.dtype.kind not in "fiu":
            raise ValueError(f"{name}: array {k!r} has dtype {v.dtype}; arrays must hold real "
                             f"numbers (float or int)")
        if v.ndim not in (1, 2) or v.shape[0] == 0:
            raise ValueError(f"{name}: array {k!r} has shape {v.shape}; arrays must be (T,) or "
                             f"(T, c) with T >= 1")
        if not np.isfinite(v).all():
            raise ValueError(f"{name}: array {k!r} holds NaN or inf")
    lengths = {k: len(v) for k, v in demo.arrays.items()}
    if len(set(lengths.values())) != 1:
        raise ValueError(f"{name}: arrays disagree in length: {lengths}")
    for field_name in ("label", "seed"):
        value = getattr(demo, field_name)
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise ValueError(f"{name}: {field_name} must be an integer, got {value!r}")
    if demo.label < -1:
        raise ValueError(f"{name}: label {demo.label} is out of range (>= 0, or -1 for none)")


def _is_dataset(path: Path) -> bool:
    try:
        meta = json.loads((path / "meta.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(meta, dict) and meta.get("format") == FORMAT


_DATASET_ENTRIES = {"meta.json", "demos"}


def _foreign_files(path: Path) -> list[str]:
    """Entries of a dataset directory that are not part of the dataset (a user's own files)."""
    out = [p.name for p in path.iterdir() if p.name not in _DATASET_ENTRIES]
    demos = path / "demos"
    if demos.is_dir():
        out += [f"demos/{p.name}" for p in demos.iterdir()
                if not (p.is_file() and p.suffix == ".npz")]
    return sorted(out)


def _temp_name(path: Path, kind: str) -> Path:
    return path.with_name(f".{path.name}.{kind}-{os.getpid()}-{secrets.token_hex(4)}")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def clean_stale_temporaries(path: str | os.PathLike, max_age_s: float = 86400.0) -> list[Path]:
    """Remove the temporaries (``.NAME.tmp-PID-*``, ``.NAME.old-PID-*``) that writers of the
    dataset ``path`` left behind when they were killed: those whose process is gone, or older
    than ``max_age_s``. Only names of this pattern are touched. Returns what was removed."""
    path = Path(path)
    removed = []
    if not path.parent.is_dir():
        return removed
    for kind in ("tmp", "old"):
        for p in path.parent.glob(f".{path.name}.{kind}-*"):
            try:
                pid = int(p.name[len(f".{path.name}.{kind}-"):].split("-")[0])
            except ValueError:
                continue
            try:
                old = time.time() - p.lstat().st_mtime > max_age_s
            except FileNotFoundError:
                continue
            if (pid != os.getpid() and not _alive(pid)) or old:
                shutil.rmtree(p, ignore_errors=True)
                removed.append(p)
    return removed


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two directories (Linux renameat2 RENAME_EXCHANGE); False where the
    system cannot."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    res = renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange)
    if res == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP):
        return False
    raise OSError(err, f"cannot swap {a} and {b}: {os.strerror(err)}")


def save_dataset(path: str | os.PathLike, demos: Sequence[Demonstration],
                 info: Mapping | None = None, *, overwrite: bool = False) -> Path:
    """Write ``demos`` to the directory ``path`` atomically.

    ``path`` may be absent or an empty directory. An existing dataset there is replaced only
    with ``overwrite=True`` (and only if it holds nothing but the dataset's own files); any
    other non-empty directory is refused. Nothing is changed when it refuses.

    The dataset is built in a temporary sibling directory (created with the user's umask, e.g.
    0755) and moved into place by one atomic rename, or, to replace a dataset, one atomic
    exchange (Linux; elsewhere two renames) after which the old dataset is removed. A reader
    therefore sees the old or the new dataset, never a half one; of two concurrent writers, one
    publishes whole and the other fails with a message (or, with ``overwrite=True``, replaces
    it whole). Temporaries of killed writers are cleaned first (see
    :func:`clean_stale_temporaries`).
    """
    path = Path(path)
    if not isinstance(overwrite, bool):
        raise ValueError(f"overwrite must be True or False, got {overwrite!r}")
    if not demos:
        raise ValueError("save_dataset: no demonstrations given")
    for i, d in enumerate(demos):
        if not isinstance(d, Demonstration):
            raise ValueError(f"save_dataset: demo {i} is a {type(d).__name__}, not a "
                             f"Demonstration")
        _check_record(i, d)
    if info is not None and not isinstance(info, Mapping):
        raise ValueError(f"save_dataset: info must be a mapping, got {type(info).__name__}")

    def check_target() -> bool:
        """Whether a dataset is there to replace; raises if the target may not be written."""
        if not path.exists():
            return False
        if not path.is_dir():
            raise FileExistsError(f"save_dataset: {path} exists and is not a directory; "
                                  f"nothing was written")
        if not any(path.iterdir()):
            return False
        if not _is_dataset(path):
            raise FileExistsError(f"save_dataset: {path} is a non-empty directory that is not a "
                                  f"tacpromp dataset; refusing to write into it (nothing was "
                                  f"changed). Choose another path")
        if not overwrite:
            raise FileExistsError(f"save_dataset: a dataset exists at {path}; pass "
                                  f"overwrite=True to replace it (nothing was changed)")
        foreign = _foreign_files(path)
        if foreign:
            raise FileExistsError(f"save_dataset: the dataset at {path} also holds files that are "
                                  f"not part of it ({', '.join(foreign[:5])}); refusing to "
                                  f"replace it (nothing was changed)")
        return True

    check_target()
    path.parent.mkdir(parents=True, exist_ok=True)
    clean_stale_temporaries(path)
    tmp = _temp_name(path, "tmp")
    os.mkdir(tmp)                       # the umask applies (mkdtemp would make it 0700)
    try:
        os.mkdir(tmp / "demos")
        for i, d in enumerate(demos):
            np.savez(tmp / "demos" / f"{i:05d}.npz",
                     label=np.int64(d.label), seed=np.int64(d.seed),
                     **{k: np.asarray(v, dtype=np.float64) for k, v in d.arrays.items()})
        meta = {"format": FORMAT, "version": VERSION, "count": len(demos),
                "units": UNITS, "quaternion_order": "wxyz", "id": secrets.token_hex(8),
                "info": dict(info or {})}
        (tmp / "meta.json").write_text(json.dumps(meta, indent=2, default=str))
        _publish(tmp, path, check_target)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return path


def _publish(tmp: Path, path: Path, check_target) -> None:
    """Move the finished dataset ``tmp`` to ``path``: a rename onto nothing (or an empty
    directory), else an exchange with the dataset there, whose old copy is then removed."""
    for _ in range(10):
        replace = check_target()        # again: another writer may have published meanwhile
        if not replace:
            try:
                os.rename(tmp, path)    # atomic; fails if a non-empty directory appeared
                return
            except OSError as e:
                if e.errno not in (errno.ENOTEMPTY, errno.EEXIST):
                    raise
                continue                # someone published first: look again
        if _exchange(tmp, path):
            shutil.rmtree(tmp, ignore_errors=True)       # now the old dataset
            return
        old = _temp_name(path, "old")   # no atomic exchange here: two renames
        try:
            os.rename(path, old)
        except FileNotFoundError:
            continue
        try:
            os.rename(tmp, path)
        except OSError:
            os.rename(old, path)
            raise
        shutil.rmtree(old, ignore_errors=True)
        return
    raise RuntimeError(f"save_dataset: could not publish {path}: it kept changing")


def _read_meta(meta_file: Path) -> dict:
    try:
        meta = json.loads(meta_file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"corrupt dataset: {meta_file} is not valid JSON ({e})") from None
    if not isinstance(meta, dict):
        raise ValueError(f"corrupt dataset: {meta_file} holds a JSON {type(meta).__name__}, "
                         f"expected an object {{\"format\": {FORMAT!r}, ...}}")
    if meta.get("format") != FORMAT:
        raise ValueError(f"{meta_file}: format is {meta.get('format')!r}, expected {FORMAT!r}")
    version = meta.get("version", VERSION)
    if isinstance(version, bool) or version != VERSION:
        raise ValueError(f"{meta_file}: unknown format version {version!r}; this library reads "
                         f"version {VERSION}")
    order = meta.get("quaternion_order", "wxyz")
    if order != "wxyz":
        raise ValueError(f"{meta_file}: quaternion_order is {order!r}; only 'wxyz' is supported "
                         f"(convert with tacpromp_torch.orientation.xyzw_to_wxyz)")
    for key in ("count", "num_labels"):
        value = meta.get(key)
        if value is not None and (isinstance(value, bool) or not isinstance(value, int)
                                  or value < 0):
            raise ValueError(f"{meta_file}: {key} must be a non-negative integer, got {value!r}")
    if "info" in meta and not isinstance(meta["info"], dict):
        raise ValueError(f"{meta_file}: info must be an object, got {type(meta['info']).__name__}")
    return meta


def _scalar_int(z, key: str, f: Path) -> int:
    if key not in z.files:
        return -1
    v = z[key]
    if v.ndim != 0 or v.dtype.kind not in "iu":
        raise ValueError(f"corrupt dataset record {f}: {key} must be an integer scalar, got "
                         f"{v.dtype} of shape {v.shape}")
    return int(v)


def load_dataset(path: str | os.PathLike) -> DemoDataset:
    """Load a dataset directory written by :func:`save_dataset` (or by a user's own recorder).

    Should a writer replace the dataset while it is read, the read starts again (the dataset's
    ``id`` in ``meta.json`` tells)."""
    path = Path(path)
    meta_file = path / "meta.json"
    if not path.is_dir():
        raise FileNotFoundError(f"no dataset directory at {path}")
    for _ in range(5):
        if not meta_file.is_file():
            raise FileNotFoundError(f"{path} is not a tacpromp dataset: {meta_file} is missing")
        meta = _read_meta(meta_file)
        try:
            demos = _read_records(path, meta)
        except (FileNotFoundError, ValueError):
            if _same_dataset(meta_file, meta):
                raise
            continue                    # replaced while reading: read the new one
        if _same_dataset(meta_file, meta):
            return DemoDataset(demos, meta)
    raise RuntimeError(f"{path} kept changing while it was read")


def _same_dataset(meta_file: Path, meta: dict) -> bool:
    try:
        return json.loads(meta_file.read_text()) == meta
    except (OSError, ValueError):
        return False


def _record_files(path: Path, meta: dict) -> list[Path]:
    files = sorted((path / "demos").glob("*.npz"))
    if len(files) != meta.get("count", len(files)):
        raise ValueError(f"corrupt dataset {path}: meta.json says {meta.get('count')} demos, "
                         f"found {len(files)} files in demos/")
    return files


def _read_record(f: Path, index: int, num_labels) -> Demonstration:
    try:
        with np.load(f, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files if k not in ("label", "seed")}
            label = _scalar_int(z, "label", f)
            seed = _scalar_int(z, "seed", f)
    except ValueError as e:
        if str(e).startswith("corrupt dataset record"):
            raise
        raise ValueError(f"corrupt dataset record {f}: {e}") from None
    except FileNotFoundError:
        raise
    except Exception as e:  # zipfile errors of a damaged file
        raise ValueError(f"corrupt dataset record {f}: {e}") from None
    demo = Demonstration(arrays, label, seed)
    _check_record(index, demo, where=f"dataset record {f}")
    if num_labels is not None and label >= num_labels:
        raise ValueError(f"dataset record {f}: label {label} is out of range for "
                         f"num_labels={num_labels}")
    return demo


def _read_records(path: Path, meta: dict) -> list[Demonstration]:
    files = _record_files(path, meta)
    num_labels = meta.get("num_labels")
    return [_read_record(f, i, num_labels) for i, f in enumerate(files)]


class DemoChunks:
    """The demonstrations of a dataset directory (:func:`save_dataset`'s format) read a chunk
    at a time, for ``model.fit_stream(chunks)`` and ``DemoDataModule(chunks=...)``: at most
    ``chunk_size`` demos are in memory at once.

    Iterating yields, per chunk, the trajectories of :meth:`DemoDataset.trajectories`
    (``layout``, ``sources``, ``dtype``) or, with ``context`` (True: the dataset's
    ``info.context.groups``; or a mapping {group: array name}), the pair (trajectories,
    :meth:`DemoDataset.context`). Re-iterable: each iteration reads the files again (and
    refuses a dataset replaced in between: its ``meta.json`` must not change).

    Example::

        chunks = DemoChunks("/data/train", {"tactile": 15, "hand": 5, "arm": 7}, 500)
        model.fit_stream(chunks)
    """

    def __init__(self, path: str | os.PathLike, layout: Mapping[str, int], chunk_size: int = 256,
                 sources: Mapping[str, str] | None = None, context=None,
                 dtype: torch.dtype = torch.float64):
        if not isinstance(chunk_size, int) or isinstance(chunk_size, bool) or chunk_size < 1:
            raise ValueError(f"chunk_size must be an int >= 1, got {chunk_size!r}")
        self.path = Path(path)
        meta_file = self.path / "meta.json"
        if not meta_file.is_file():
            raise FileNotFoundError(f"{self.path} is not a tacpromp dataset: {meta_file} is "
                                    f"missing")
        self.meta = _read_meta(meta_file)
        self.files = _record_files(self.path, self.meta)
        self.layout, self.chunk_size, self.sources = dict(layout), chunk_size, sources
        self.dtype = dtype
        self.context = context

    def __len__(self) -> int:
        return len(self.files)

    def __iter__(self):
        if not _same_dataset(self.path / "meta.json", self.meta):
            raise RuntimeError(f"{self.path} changed since these chunks were opened")
        num_labels = self.meta.get("num_labels")
        for lo in range(0, len(self.files), self.chunk_size):
            part = DemoDataset([_read_record(f, lo + i, num_labels) for i, f in
                                enumerate(self.files[lo:lo + self.chunk_size])], self.meta)
            traj = part.trajectories(self.layout, self.sources, self.dtype)
            if self.context is None or self.context is False:
                yield traj
            else:
                groups = None if self.context is True else self.context
                yield traj, part.context(groups, self.dtype)
