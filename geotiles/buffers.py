"""Large working arrays kept from one chunk of a job to the next, per thread.

Why: a fresh array of a few hundred MB pays a page fault per page every time it is made. On a
virtual machine whose host backs guest memory lazily that is slow and erratic: on this project's
machine, filling a fresh 190 MB array took 0.04-2.0 s against 0.02 s to refill it, and decoding
the 9 chunk windows of the cut benchmark's raster took 13-17 s of CPU into fresh arrays against
8 s into one reused array. A job that reuses its memory pays those faults once.
"""

from __future__ import annotations

import threading
from collections.abc import Hashable

import numpy as np
from numpy.typing import DTypeLike

_local = threading.local()


def reused(key: Hashable, shape: tuple[int, ...], dtype: DTypeLike) -> np.ndarray:
    """An uninitialised C-contiguous array of ``shape`` and ``dtype`` in memory that this thread
    keeps under ``key`` (grown when too small, never shrunk), until :func:`release`.

    The caller owns the contents until it asks for the same key again."""
    pool = getattr(_local, "pool", None)
    if pool is None:
        pool = _local.pool = {}
    dtype = np.dtype(dtype)
    size = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    memory = pool.get(key)
    if memory is None or memory.size < size:
        memory = pool[key] = np.empty(max(size, 1), np.uint8)  # numpy aligns it for any dtype
    return memory[:size].view(dtype).reshape(shape)


def release() -> None:
    """Drop this thread's kept arrays (at the end of a job run in a long-lived thread)."""
    _local.pool = {}
