"""Open3D's threads: how many the scan's ICP and the other Open3D steps may use.

Open3D (0.20, the pinned wheel) runs its parallel loops on oneTBB, which uses every CPU of the
process and ignores ``OMP_NUM_THREADS``. TBB's work stealing makes the order of a parallel sum
vary from run to run, so the ICP of a scan (``perception.scan.refine_poses``) differs in the
last bits between two runs of the same bed with more than one thread; through the fitted caps
those bits reach the plan (1e-9 m in a waypoint, 1 ms in a segment's rounded duration). With one
thread it is the same every time. ``open3d_threads(1)`` gives that for a block: a bed run as one
task beside others (one CPU each: ``evaluate.evaluate_beds`` in parallel, on Ray) uses it, and so
can a test that compares such a run with one made here.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
from collections.abc import Iterator
from pathlib import Path
from typing import Any

# oneTBB's stable entry points (tbb::detail::r1) behind tbb::global_control
_CREATE = "_ZN3tbb6detail2r16createERNS0_2d114global_controlE"
_DESTROY = "_ZN3tbb6detail2r17destroyERNS0_2d114global_controlE"
_ACTIVE = "_ZN3tbb6detail2r127global_control_active_valueEi"
_MAX_ALLOWED_PARALLELISM = 0


class _GlobalControl(ctypes.Structure):
    """The layout of ``tbb::detail::d1::global_control`` (value, reserved, parameter)."""

    _fields_ = [("value", ctypes.c_size_t), ("reserved", ctypes.c_ssize_t), ("param", ctypes.c_int)]


@functools.cache
def _tbb() -> tuple[Any, Any, Any] | None:
    """Open3D's own libtbb (loaded with Open3D): its (create, destroy, active_value), or None where
    there is none to find (another build of Open3D)."""
    import open3d

    for lib in sorted(Path(open3d.__file__).parent.glob("libtbb*.so*")):
        try:
            tbb = ctypes.CDLL(str(lib))
            create, destroy, active = (getattr(tbb, name) for name in (_CREATE, _DESTROY, _ACTIVE))
        except (OSError, AttributeError):
            continue
        active.restype = ctypes.c_size_t
        return create, destroy, active
    return None


def open3d_threads_now() -> int | None:
    """The most threads Open3D's parallel loops may use now (None: unknown, no TBB found)."""
    tbb = _tbb()
    return None if tbb is None else int(tbb[2](_MAX_ALLOWED_PARALLELISM))


@contextlib.contextmanager
def open3d_threads(n: int | None) -> Iterator[bool]:
    """At most ``n`` threads for Open3D inside the block (None: no change); yields whether the
    limit is in force (False where Open3D's TBB cannot be found, another build: then no change)."""
    tbb = None if n is None else _tbb()
    if tbb is None:
        yield False
        return
    create, destroy, _ = tbb
    control = _GlobalControl(max(int(n), 1), 0, _MAX_ALLOWED_PARALLELISM)
    create(ctypes.byref(control))
    try:
        yield True
    finally:
        destroy(ctypes.byref(control))
