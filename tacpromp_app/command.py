"""What the commands (``train.py``, ``infer.py``, ``python -m tacpromp_app.record``) share."""
from __future__ import annotations

import sys


def run_command(fn, cfg):
    """``fn(cfg)``; a config or data error is one line ``error: ...`` on stderr and exit status 2."""
    try:
        return fn(cfg)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
