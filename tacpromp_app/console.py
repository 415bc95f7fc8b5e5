"""What a command prints: a few lines a person reads, and a log file with everything else.

Quiet (the default), :class:`Console` points the process's file descriptors 1 and 2 at the log
file, so whatever the libraries write goes there: PyBullet's C-level messages (``argv[0]=``,
``b3Warning ... URDF_GEOM_PLANE``, also from the recording's worker processes), Lightning's
info lines (GPU/TPU, tips) and every Python warning. The command's own lines and progress bars
go to the terminal through a copy of the original stdout. ``verbose=True`` redirects nothing:
everything, the detail lines included, is printed as it comes.
"""
from __future__ import annotations

import ctypes
import os
import sys
import time
from contextlib import contextmanager
from pathlib import Path

from tqdm import tqdm


def _flush_c_stdio() -> None:
    """Flush C's stdio buffers (PyBullet prints with printf) into the descriptor they go to now."""
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):
        pass


class Console:
    """``with Console(run_dir / "train.log", verbose=False) as con:`` ... ``con.line(text)``.

    - :meth:`line`: a line on the terminal (and in the log);
    - :meth:`detail`: a line in the log (on the terminal when verbose);
    - :meth:`bar`: a tqdm progress bar on the terminal, gone when done;
    - :meth:`shown`: library output (its own tqdm bars) on the terminal for a while;
    - :meth:`stage`: times a step of the command and prints one line for it.
    """

    def __init__(self, log_path: str | os.PathLike, verbose: bool = False, progress: bool = True):
        self.log_path = Path(log_path)
        self.verbose = verbose
        self.progress = progress

    def __enter__(self) -> "Console":
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self.log = open(self.log_path, "a", buffering=1)
        self._saved: dict[int, int] = {}
        self._own_out = False
        self.out = sys.stdout
        if self.verbose:
            return self
        sys.stdout.flush()
        sys.stderr.flush()
        _flush_c_stdio()
        try:     # the terminal (or whatever stdout is) keeps a descriptor of its own
            self.out = os.fdopen(os.dup(sys.stdout.fileno()), "w", buffering=1)
            self._own_out = True
        except (AttributeError, OSError, ValueError):
            pass  # a stdout without a descriptor (a notebook, pytest's capsys) stays as it is
        for fd in (1, 2):
            self._saved[fd] = os.dup(fd)
            os.dup2(self.log.fileno(), fd)
        return self

    def __exit__(self, *exc) -> None:
        for stream in (sys.stdout, sys.stderr, self.out):
            stream.flush()
        _flush_c_stdio()
        for fd, saved in self._saved.items():
            os.dup2(saved, fd)
            os.close(saved)
        if self._own_out:
            self.out.close()
        self.log.close()

    def line(self, text: str = "") -> None:
        print(text, file=self.out, flush=True)
        if not self.verbose:
            print(text, file=self.log)

    def detail(self, text: str) -> None:
        print(text, file=self.out if self.verbose else self.log, flush=True)

    def bar(self, iterable=None, **kwargs) -> tqdm:
        return tqdm(iterable, file=self.out, disable=not self.progress, leave=self.verbose,
                    dynamic_ncols=True, **kwargs)

    @contextmanager
    def shown(self):
        """Python-level output (a library's own tqdm bar) on the terminal inside the block;
        C-level output still goes to the log."""
        saved = sys.stdout, sys.stderr
        sys.stdout = sys.stderr = self.out
        try:
            yield
        finally:
            sys.stdout, sys.stderr = saved

    @contextmanager
    def stage(self, name: str):
        """Yields a list: what the block appends to it is the stage's line, with its time."""
        t0 = time.perf_counter()
        parts: list[str] = []
        yield parts
        self.line(f"{name:<10s} {'; '.join(parts):<64s} {time.perf_counter() - t0:6.1f} s")
