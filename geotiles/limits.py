"""Upper bounds of the size options, in one place: past them a value is a typo, not a plan.

They keep one mistyped number from allocating tens of gigabytes before anything is checked.
The plan-size checks of the commands compare the work with the free disk besides.
"""

from __future__ import annotations

import os

from .errors import InputError

MAX_TILE_PX = 4096  # a 4096 px RGB tile is 48 MiB decoded
MAX_SCALES = 12
MAX_VIEW_PX = 4096  # side of a simulated UAV view
MAX_IMAGE_SIZE = 2048  # network input side (ConvNeXt-T is trained at 224-384)
MAX_VIEWS_PER_ALTITUDE = 100
MAX_ALTITUDE_M = 10_000.0
# A plan past this many tiles or views is a typo (a spacing of 0.001 m) until --force.
MAX_PLANNED_TILES = 20_000_000
# Seeds: numpy's legacy seeding and many tools take 32 bits; past that a seed is a typo.
MAX_SEED = 2**32 - 1
# A ground length past this (a leg, a jitter, a shift, a buffer) is not a UAV's or a map's.
MAX_GROUND_M = 100_000.0
# Past any survey UAV's cruise (multirotors 5-20 m/s, fixed wings 15-40 m/s).
MAX_SPEED_M_S = 100.0
# Past half the Earth's circumference (20,015 km) a distance bounds nothing on Earth.
MAX_EARTH_DISTANCE_M = 20_100_000.0


def check_workers(count: int, *, force: bool = False, what: str = "{workers}",
                  path: str | None = None) -> None:
    """Refuse more worker processes than this machine has cores unless ``force``: past that
    they only compete for the cores and the memory (100,000 of them are a typo, not a plan).
    ``what`` names the count in the message (``{workers}``: the caller's argument)."""
    cores = os.cpu_count() or 1
    if count > cores and not force:
        raise InputError(path, f"{what} asks for {count:,} worker processes, more than the "
                               f"{cores} cores of this machine; ask for fewer, or pass {{force}} "
                               "if you mean it",
                         arguments={"workers": "workers", "force": "force=True"})
