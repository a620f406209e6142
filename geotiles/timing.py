"""Seconds spent per named stage of a long job, summable across worker processes."""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager


class StageTimes:
    """Accumulated seconds per stage; cheap enough (about a microsecond a stage) to time every tile."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] += time.perf_counter() - start

    def add(self, seconds: dict[str, float]) -> None:
        """Fold in another process's stages (plain dict, so it pickles back from a worker)."""
        for name, value in seconds.items():
            self.seconds[name] += value
