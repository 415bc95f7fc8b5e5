"""Record (simulate and cache) an experiment's datasets: ``python -m tacpromp_app.record +exp=hardness``.

Writes the train and test splits of the configured scene to ``data.root`` (see
:mod:`tacpromp_app.datasets`); a split already cached is left as it is. The configs are the
package's ``conf/`` (the checkout's ``conf/``, shipped with the package when installed).
"""
from __future__ import annotations

import os

import hydra
from omegaconf import DictConfig, OmegaConf

from .command import run_command
from .config import validate
from .datasets import SPLITS, ensure_dataset


def record(cfg: DictConfig) -> list:
    """The dataset directories of both splits, simulated where not cached yet."""
    cfg = validate(cfg)
    print(OmegaConf.to_yaml({"seed": cfg.seed, "data": cfg.data, "scene": cfg.scene}))
    return [ensure_dataset(cfg, split, progress=cfg.progress_bar) for split in SPLITS]


@hydra.main(version_base="1.3", config_path="conf", config_name="config")
def main(cfg: DictConfig) -> None:
    run_command(record, cfg)


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    main()
