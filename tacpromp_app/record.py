"""Record (simulate and cache) an experiment's datasets: ``python -m tacpromp_app.record +exp=hardness``.

Writes the train and test splits of the configured scene to ``data.root`` (see
:mod:`tacpromp_app.datasets`); a split already cached is left as it is. The configs are the
package's ``conf/`` (the checkout's ``conf/``, shipped with the package when installed).
"""
from __future__ import annotations

import os
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

from .command import run_command
from .config import validate
from .console import Console
from .datasets import SPLITS, ensure_dataset


def record(cfg: DictConfig) -> list:
    """The dataset directories of both splits, simulated where not cached yet (PyBullet's
    messages go to ``data.root/record.log``; ``verbose=true`` prints them)."""
    cfg = validate(cfg)
    with Console(Path(cfg.data.root) / "record.log", cfg.verbose, cfg.progress_bar) as con:
        con.detail(OmegaConf.to_yaml({"seed": cfg.seed, "data": cfg.data, "scene": cfg.scene}))
        paths = []
        for split in SPLITS:
            with con.stage(split) as say, con.shown():
                paths.append(ensure_dataset(cfg, split, progress=cfg.progress_bar, log=con.detail))
                say.append(str(paths[-1]))
        return paths


@hydra.main(version_base="1.3", config_path="conf", config_name="config")
def main(cfg: DictConfig) -> None:
    run_command(record, cfg)


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    main()
