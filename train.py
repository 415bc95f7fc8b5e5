"""Run an experiment end to end: ``python train.py +exp=hardness`` (or ``+exp=multi_object``).

The Hydra entry point of :func:`tacpromp_app.train.train` (configs: ``conf/``).
"""
import hydra
from omegaconf import DictConfig

from tacpromp_app.command import run_command
from tacpromp_app.train import train


@hydra.main(version_base="1.3", config_path="conf", config_name="config")
def main(cfg: DictConfig) -> None:
    run_command(train, cfg)


if __name__ == "__main__":
    main()
