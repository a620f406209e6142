"""What the benchmarks measure with: wall and CPU seconds of a block or a call, page faults,
resident memory, the machine and its load, the median of repeats and the ratio of two
measurements made in one run.

The machine the benchmarks run on is shared with other jobs: a time alone says little, so the
scripts compare things measured side by side in the same run (:func:`ratio`), give CPU seconds
beside wall seconds (CPU time barely moves when other jobs take cores away) and print the
machine's load with their results (:func:`machine`).
"""

from __future__ import annotations

import os
import platform
import resource
import statistics
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path


@dataclass
class Timing:
    """What :func:`stopwatch` measured of its block; zeros until the block ends."""

    wall_s: float = 0.0
    cpu_s: float = 0.0
    page_faults: int = 0  # minor ones: on a VM whose host backs memory lazily each costs µs


def cpu_seconds(*, own: bool = True, children: bool = False) -> float:
    """CPU seconds (user + system) of this process and/or of its finished child processes."""
    seconds = time.process_time() if own else 0.0
    if children:
        usage = resource.getrusage(resource.RUSAGE_CHILDREN)
        seconds += usage.ru_utime + usage.ru_stime
    return seconds


def page_faults(*, own: bool = True, children: bool = False) -> int:
    """Minor page faults of this process and/or of its finished child processes."""
    who = ([resource.RUSAGE_SELF] if own else []) + ([resource.RUSAGE_CHILDREN] if children else [])
    return sum(resource.getrusage(w).ru_minflt for w in who)


@contextmanager
def stopwatch(*, own: bool = True, children: bool = False) -> Iterator[Timing]:
    """Times the block: wall seconds, and the CPU seconds and page faults of this process
    (``own``) and/or of the child processes that finished inside it (``children``)."""
    timing = Timing()
    faults = page_faults(own=own, children=children)
    cpu = cpu_seconds(own=own, children=children)
    wall = time.perf_counter()  # last in, first out: the wall time holds only the block
    try:
        yield timing
    finally:
        timing.wall_s = time.perf_counter() - wall
        timing.cpu_s = cpu_seconds(own=own, children=children) - cpu
        timing.page_faults = page_faults(own=own, children=children) - faults


def repeat_seconds(function: Callable[[], object], repeats: int, warmup: int = 0) -> list[float]:
    """Wall seconds of each of ``repeats`` calls of ``function``, after ``warmup`` untimed ones."""
    for _ in range(warmup):
        function()
    seconds = []
    for _ in range(repeats):
        with stopwatch() as timing:
            function()
        seconds.append(timing.wall_s)
    return seconds


def median(values: Sequence[float]) -> float:
    """The median of repeats: what a shared machine gave most of the time."""
    return float(statistics.median(values))


def ratio(numerator: float | Timing | Sequence[float], denominator: float | Timing | Sequence[float]) -> float:
    """``numerator / denominator`` of two measurements made in the same run, so that the machine's
    load of the moment falls on both. Each is a number, a :class:`Timing` (its wall seconds) or
    the repeats of one measurement (their median)."""

    def value(measured) -> float:
        if isinstance(measured, Timing):
            return measured.wall_s
        if isinstance(measured, (int, float)):
            return float(measured)
        return median(measured)

    return value(numerator) / value(denominator)


def peak_rss_mb(*, children: bool = False) -> float:
    """The peak resident memory of this process (or of its largest finished child), MiB."""
    who = resource.RUSAGE_CHILDREN if children else resource.RUSAGE_SELF
    return resource.getrusage(who).ru_maxrss / 1024  # Linux reports KiB


def rss_bytes(pid: int | str = "self") -> int:
    """The resident memory of a process now (0 once it is gone)."""
    try:
        with open(f"/proc/{pid}/status") as status:
            for line in status:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def available_memory_gb() -> float:
    """The machine's available memory (MemAvailable), GB."""
    with open("/proc/meminfo") as meminfo:
        fields = dict(line.split(":", 1) for line in meminfo)
    return int(fields["MemAvailable"].split()[0]) / 1e6


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def load_average() -> float:
    """The machine's load average over the last minute."""
    return os.getloadavg()[0]


@dataclass(frozen=True)
class Machine:
    cpu: str
    cores: int
    load: float  # the load average over the last minute when it was read
    date: str  # UTC
    python: str = platform.python_version()
    torch: str | None = None  # torch's version where the benchmark runs it, else None

    def header(self) -> str:
        """The line a results file opens with: what ran it and how busy it was."""
        software = f", Python {self.python}" + (f", torch {self.torch}" if self.torch else "")
        return f"{self.cpu}, {self.cores} cores, load average {self.load:.1f}{software}, {self.date}"


def machine() -> Machine:
    """The machine and its load now; torch's version if this process has imported it."""
    torch = sys.modules.get("torch")
    return Machine(cpu_name(), os.cpu_count() or 1, load_average(),
                   datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"), platform.python_version(),
                   getattr(torch, "__version__", None))


def publish(target: Path, lines: Sequence[str]) -> Path:
    """Write a results file's ``lines`` atomically, print them and where they went."""
    from geotiles.outputs import write_text_atomic

    write_text_atomic(target, "\n".join(lines))
    print("\n".join(lines))
    print(f"written to {target}")
    return target
