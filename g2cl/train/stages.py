"""What a training says while it runs, and what running out of memory in one of its stages is
called.

A training spends minutes in stages that show no progress bar when stderr is not a terminal (a
batch job, a log file) or that have none at all: building the encoder (a first download of its
weights), decoding the images into the cache, validating, an epoch. Each stage says what it does
when it starts, unless the run is quiet, so a slow one (under a memory limit, on a slow disk) is
never silent; and memory that runs out in it is one line naming the stage, not a traceback.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager

from geotiles.errors import InputError, literal

Log = Callable[[str], None]
# Where a stage's size comes from, for the advice of a stage that ran out of memory.
SIZES = {"batch_size": "batch_size", "image_size": "image_size"}


def out_of_memory(exc: BaseException) -> str | None:
    """'GPU memory' or 'memory' when ``exc`` is an allocation that failed, else None: Python's
    MemoryError, or the RuntimeError of torch's CPU allocator or of CUDA."""
    if isinstance(exc, MemoryError):
        return "memory"
    if not isinstance(exc, RuntimeError):
        return None
    text = str(exc)
    if type(exc).__name__ == "OutOfMemoryError" or "CUDA out of memory" in text:
        return "GPU memory"
    if "can't allocate memory" in text or "DefaultCPUAllocator" in text:
        return "memory"
    return None


@contextmanager
def stage(what: str, log: Log | None, *, sized: bool = False) -> Iterator[None]:
    """Say that ``what`` starts (through ``log``; None: quietly), and turn memory running out in
    it into one InputError naming it; ``sized``: the stage's memory grows with the batch and the
    image size, which the advice then names."""
    if log is not None:
        log(what)
    try:
        yield
    except (MemoryError, RuntimeError) as exc:
        memory = out_of_memory(exc)
        if memory is None:
            raise
        advice = ("; lower {batch_size} or {image_size}" if sized else
                  "; free memory or raise the process's limit (ulimit -v)")
        raise InputError(None, f"not enough {memory} for {literal(what) if sized else what}"
                               f"{advice}", arguments=SIZES if sized else None) from None
