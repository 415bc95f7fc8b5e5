"""Infer the arm and hand motion for a desired tactile response with a trained checkpoint.

    python infer.py +exp=hardness checkpoint=outputs/DATE/TIME/tacpromp.ckpt target.index=3
    python infer.py ... execute=true render=true

The Hydra entry point of :func:`tacpromp_app.infer.infer` (configs: ``conf/infer.yaml``).
"""
import hydra
from omegaconf import DictConfig

from tacpromp_app.command import run_command
from tacpromp_app.infer import infer


@hydra.main(version_base="1.3", config_path="conf", config_name="infer")
def main(cfg: DictConfig) -> None:
    run_command(infer, cfg)


if __name__ == "__main__":
    main()
