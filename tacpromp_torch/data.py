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

and optional scalars ``label`` (interaction index, for evaluation only, never for training) and
``seed``. Any other array of shape (T, c) may be added and selected through ``sources``; a user
recording on a real robot writes the same files (see :func:`save_dataset`).
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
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


def _check_record(i: int, demo: Demonstration) -> None:
    lengths = {k: len(v) for k, v in demo.arrays.items()}
    if len(set(lengths.values())) != 1:
        raise ValueError(f"demo {i}: arrays disagree in length: {lengths}")
    for k, v in demo.arrays.items():
        if not np.isfinite(v).all():
            raise ValueError(f"demo {i}: array {k!r} holds NaN or inf")


def save_dataset(path: str | os.PathLike, demos: Sequence[Demonstration],
                 info: Mapping | None = None) -> Path:
    """Write ``demos`` to the directory ``path`` atomically.

    The dataset is built in a temporary sibling directory and moved into place at the end, so a
    crash or a bad record never leaves a half-written dataset, and an existing dataset at ``path``
    is replaced only once the new one is complete.
    """
    path = Path(path)
    if not demos:
        raise ValueError("save_dataset: no demonstrations given")
    for i, d in enumerate(demos):
        _check_record(i, d)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    try:
        (tmp / "demos").mkdir()
        for i, d in enumerate(demos):
            np.savez(tmp / "demos" / f"{i:05d}.npz",
                     label=np.int64(d.label), seed=np.int64(d.seed),
                     **{k: np.asarray(v, dtype=np.float64) for k, v in d.arrays.items()})
        meta = {"format": FORMAT, "version": VERSION, "count": len(demos),
                "units": UNITS, "quaternion_order": "wxyz", "info": dict(info or {})}
        (tmp / "meta.json").write_text(json.dumps(meta, indent=2, default=str))
        old = None
        if path.exists():
            old = path.with_name(f".{path.name}.old-{os.getpid()}")
            os.replace(path, old)
        os.replace(tmp, path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def load_dataset(path: str | os.PathLike) -> DemoDataset:
    """Load a dataset directory written by :func:`save_dataset` (or by a user's own recorder)."""
    path = Path(path)
    meta_file = path / "meta.json"
    if not path.is_dir():
        raise FileNotFoundError(f"no dataset directory at {path}")
    if not meta_file.is_file():
        raise FileNotFoundError(f"{path} is not a tacpromp dataset: {meta_file} is missing")
    try:
        meta = json.loads(meta_file.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"corrupt dataset: {meta_file} is not valid JSON ({e})") from None
    if meta.get("format") != FORMAT:
        raise ValueError(f"{meta_file}: format is {meta.get('format')!r}, expected {FORMAT!r}")
    files = sorted((path / "demos").glob("*.npz"))
    if len(files) != meta.get("count", len(files)):
        raise ValueError(f"corrupt dataset {path}: meta.json says {meta.get('count')} demos, "
                         f"found {len(files)} files in demos/")
    demos = []
    for f in files:
        try:
            with np.load(f, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files if k not in ("label", "seed")}
                label = int(z["label"]) if "label" in z.files else -1
                seed = int(z["seed"]) if "seed" in z.files else -1
        except Exception as e:  # zipfile / value errors of a damaged file
            raise ValueError(f"corrupt dataset record {f}: {e}") from None
        demo = Demonstration(arrays, label, seed)
        _check_record(len(demos), demo)
        demos.append(demo)
    return DemoDataset(demos, meta)
