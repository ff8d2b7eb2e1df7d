"""Keeping the engine's native chatter out of the command's output."""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys
from collections.abc import Iterator

_LIBC = ctypes.CDLL(None)


@contextlib.contextmanager
def quiet_native_output() -> Iterator[None]:
    """Silence what the engine's C code prints (its build banner on connect, ``argv[0]=``) so a
    command's output is its own; Python-level output is unaffected."""
    saved = [os.dup(1), os.dup(2)]
    try:
        sys.stdout.flush()
        sys.stderr.flush()
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 1)
            os.dup2(null.fileno(), 2)
            yield
            _LIBC.fflush(None)  # C stdio buffers what it printed; flush it into devnull
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        os.close(saved[0])
        os.close(saved[1])
