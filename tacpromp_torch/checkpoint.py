"""Safe, atomic checkpoints of fitted models: tensors and plain values only, loaded with
``torch.load(weights_only=True)`` (no arbitrary pickle)."""
from __future__ import annotations

import inspect
import os
import tempfile
from pathlib import Path

import torch

from .mixture import TacProMPMixture
from .promp import TacProMP

FORMAT = "tacpromp-checkpoint"
VERSION = 1
_CLASSES = {"TacProMP": TacProMP, "TacProMPMixture": TacProMPMixture}


def atomic_write(path: str | os.PathLike, write) -> Path:
    """Call ``write(tmp_path)`` then move the file into place: a crash leaves the old file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)          # mkstemp's 0600 would hide results from other users
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def save_model(model: TacProMPMixture, path: str | os.PathLike, extra: dict | None = None) -> Path:
    """Write a fitted model (and JSON-like ``extra`` values) to ``path`` atomically; the
    arguments in the order of ``torch.save(obj, path)``.

    >>> save_model(model, "tacpromp.ckpt", {"dataset": "my_data"})     # doctest: +SKIP
    """
    if not isinstance(model, TacProMPMixture):
        got = repr(model) if isinstance(model, (str, os.PathLike)) else type(model).__name__
        raise TypeError(f"save_model(model, path) takes the model first, as torch.save(obj, path) "
                        f"does; got {got} as the model"
                        + (": swapped arguments?" if isinstance(path, TacProMPMixture) else ""))
    if not model.fitted:
        raise ValueError("refusing to save an unfitted model")
    payload = {"format": FORMAT, "version": VERSION, "class": type(model).__name__,
               "config": model.config(), "history": list(model.history_),
               "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
               "extra": dict(extra or {})}
    return atomic_write(path, lambda tmp: torch.save(payload, tmp))


def load_checkpoint(path: str | os.PathLike, map_location="cpu") -> tuple[TacProMPMixture, dict]:
    """Load ``(model, extra)`` from a checkpoint written by :func:`save_model`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # truncated zip, not a torch file, unsafe content
        raise ValueError(f"corrupt or unsafe checkpoint {path}: {e}") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ValueError(f"{path} is not a tacpromp checkpoint")
    if payload.get("version") != VERSION:
        raise ValueError(f"{path}: unknown checkpoint version {payload.get('version')!r}; this "
                         f"library reads version {VERSION}")
    cls = _CLASSES.get(payload.get("class"))
    if cls is None:
        raise ValueError(f"{path}: unknown model class {payload.get('class')!r}")
    config = payload.get("config")
    if not isinstance(config, dict):
        raise ValueError(f"{path}: the checkpoint has no model config")
    allowed = set(inspect.signature(cls.__init__).parameters) - {"self", "kwargs"}
    if cls is TacProMP:
        allowed |= set(inspect.signature(TacProMPMixture.__init__).parameters) - \
            {"self", "n_components"}
    unknown = sorted(set(config) - allowed)
    if unknown:
        raise ValueError(f"{path}: config has unknown key(s) {unknown}")
    try:
        model = cls(**config)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: invalid model config: {e}") from None
    state = payload.get("state_dict")
    model.validate_state_dict(state, where=str(path))
    model.load_state_dict(state)
    history = payload.get("history", [])
    if not isinstance(history, list) or not all(isinstance(h, (int, float)) for h in history):
        raise ValueError(f"{path}: history must be a list of numbers")
    model.history_ = list(history)
    extra = payload.get("extra", {})
    if not isinstance(extra, dict):
        raise ValueError(f"{path}: extra must be a dict, got {type(extra).__name__}")
    return model, extra


def load_model(path: str | os.PathLike, map_location="cpu") -> TacProMPMixture:
    return load_checkpoint(path, map_location)[0]
