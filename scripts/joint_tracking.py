#!/usr/bin/env python
"""How the arm follows a joint that jumps to speed: one joint at a time, from the rest posture.

    python scripts/joint_tracking.py [--exp hardness] [--amplitude 0.7] [--joints 1,4,7]

Executes (``sim.executor.execute``, ``arm_kind=joints``, zero sensor noise, the default joint
speed limit) two joint paths per joint, the other joints held at ``ARM_HOME``: *abrupt*, the
joint moving from rest at 6 rad/s (0.1 rad per recorded step at 60 Hz) until it has turned
``--amplitude`` rad; *smooth*, the same turn by minimum jerk over 0.5 s. Prints per joint the
largest distance [rad] between the joint's command and where it was at each motion step.
The joint acceleration limit (``eval.max_joint_accel``) is not applied: what is measured is
the servo's answer to the jump itself, which that limit is there to keep from being commanded.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--exp", default="hardness")
    ap.add_argument("--amplitude", type=float, default=0.7)
    ap.add_argument("--joints", default="1,4,7", help="1-based joint numbers")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    from hydra import compose, initialize_config_dir

    from sim.blend import min_jerk
    from sim.executor import execute
    from sim.robot import ARM_HOME
    from tacpromp_app.config import scene_config
    conf = Path(__file__).resolve().parents[1] / "conf"
    with initialize_config_dir(config_dir=str(conf), version_base=None):
        cfg = compose("config", overrides=[f"+exp={args.exp}"])
    scene = scene_config(cfg)
    T, first = 120, 20
    home = np.asarray(ARM_HOME, dtype=float)
    steps = int(np.ceil(args.amplitude / 0.1))
    out = {}
    for j in (int(x) - 1 for x in args.joints.split(",")):
        abrupt, smooth = np.tile(home, (T, 1)), np.tile(home, (T, 1))
        ramp = np.zeros(T)
        ramp[first:first + steps] = args.amplitude / steps
        abrupt[:, j] += np.cumsum(ramp)
        turn = np.zeros(T)
        turn[first:first + 30] = min_jerk(np.linspace(0, 1, 30)) * args.amplitude
        turn[first + 30:] = args.amplitude
        smooth[:, j] += turn
        lag = {}
        for name, path in (("abrupt", abrupt), ("smooth", smooth)):
            res = execute(scene, path, np.zeros((T, 5)), arm_kind="joints", sensor_noise="zero",
                          seed=0, max_joint_speed=cfg.eval.max_joint_speed)
            lag[name] = float(np.abs(res.arm_joints[:, j] - path[:, j]).max())
        out[j + 1] = lag
        print(f"joint {j + 1}: largest lag {lag['abrupt']:.3f} rad from rest to 6 rad/s in one "
              f"step, {lag['smooth']:.3f} rad by minimum jerk over 0.5 s")
    return out


if __name__ == "__main__":
    main()
