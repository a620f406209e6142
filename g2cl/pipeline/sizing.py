"""Settings that fit a region: the ground geometry from its size, batches and epochs from its
training locations.

A user's orthophoto is often a few hundred metres wide. The region pipeline's geometry (62 m
tiles every 20 m, views from 80-100 m) needs about 190 m of valid ground around each location:
a rotated view frame from 100 m is 145 x 109 m, and its diagonal turns with the heading. On a
150 x 150 m orthophoto no view fits, and on 230 x 250 m the split leaves a handful of training
locations, fewer than one batch. So the geometry is scaled down as a whole (tile size, spacing,
altitudes, position jitter and buffer by one factor, so views still match their tiles and the
buffer still spans the same share of a footprint) until the region holds a useful grid, and the
batch and the epochs then follow from the training locations the split leaves.

Only what cannot work is refused, with what would: a region too small even at the smallest
factor (altitudes a quarter of the preset's), or a split that leaves too few training
locations for a contrastive batch.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

from geotiles.errors import InputError

if TYPE_CHECKING:
    from .presets import Preset

# A grid of about 10 x 10 locations: after a 30% test split and its buffer, some 40 training
# locations remain, enough for batches of 16 locations and several steps an epoch.
WANTED_LOCATIONS = 100
MIN_FACTOR = 0.25  # 20 m above ground for an 80 m preset: lower, a UAV sees too little
MIN_LOCATIONS = 25
# InfoNCE needs negatives: a batch of fewer than 4 locations has at most 3 per anchor.
MIN_BATCH_LOCATIONS = 4
STEPS_PER_EPOCH_WANTED = 4  # several optimiser steps per pass, so an epoch is not one update
# The default preset trains Banepa (259 locations) for 12 epochs of 8 steps: about 100 steps.
# A smaller region gets more epochs up to that many steps, but at most 4 times the preset's:
# more would only memorise its few locations.
MIN_STEPS = 96
MAX_EPOCH_FACTOR = 4


@dataclass(frozen=True)
class Geometry:
    """The preset fields that are ground lengths, scaled together."""

    size_m: float
    spacing_m: float
    altitudes_m: tuple[float, ...]
    jitter_m: float
    buffer_m: float

    def scaled(self, factor: float) -> Geometry:
        return Geometry(self.size_m * factor, self.spacing_m * factor,
                        tuple(a * factor for a in self.altitudes_m), self.jitter_m * factor,
                        self.buffer_m * factor)


@dataclass(frozen=True)
class Camera:
    hfov_deg: float
    aspect: float  # frame height / width
    largest_tile_ratio: float  # largest tile side / smallest (scale_ratio ** (scales - 1))


def reach_m(geometry: Geometry, camera: Camera) -> float:
    """Ground a location needs around it, as one side of a square: its largest tile, or the
    highest view's frame turned to any heading (its diagonal) and shifted by the jitter."""
    width = 2.0 * max(geometry.altitudes_m) * math.tan(math.radians(camera.hfov_deg) / 2)
    diagonal = width * math.hypot(1.0, camera.aspect)
    return max(geometry.size_m * camera.largest_tile_ratio, diagonal + 2.0 * geometry.jitter_m)


def grid_locations(width_m: float, height_m: float, geometry: Geometry, camera: Camera) -> int:
    """Locations of a grid whose every location has its reach inside the region (an estimate:
    nodata inside the bounds removes more)."""
    reach = reach_m(geometry, camera)

    def along(side: float) -> int:
        return 0 if side < reach else int(math.floor((side - reach) / geometry.spacing_m + 1e-9)) + 1

    return along(width_m) * along(height_m)


@dataclass(frozen=True)
class RegionFit:
    factor: float
    geometry: Geometry
    locations: int  # estimated grid locations at that geometry

    def describe(self, width_m: float, height_m: float) -> str:
        g = self.geometry
        if self.factor == 1.0:
            return (f"region {width_m:.0f} x {height_m:.0f} m holds about {self.locations} "
                    "locations: the preset's geometry is kept")
        return (f"region {width_m:.0f} x {height_m:.0f} m: geometry scaled by {self.factor:.2f} "
                f"(tiles {g.size_m:.1f} m every {g.spacing_m:.1f} m, altitudes "
                f"{', '.join(f'{a:.0f}' for a in g.altitudes_m)} m, jitter {g.jitter_m:.1f} m, "
                f"buffer {g.buffer_m:.1f} m) for about {self.locations} locations")


def fit_geometry(width_m: float, height_m: float, geometry: Geometry, camera: Camera, *,
                 source: str | os.PathLike | None = None) -> RegionFit:
    """The largest factor <= 1 (in steps of 0.01) at which the region holds WANTED_LOCATIONS;
    at MIN_FACTOR, what it holds if that is at least MIN_LOCATIONS; else InputError."""
    for step in range(100, round(MIN_FACTOR * 100) - 1, -1):
        factor = step / 100
        count = grid_locations(width_m, height_m, geometry.scaled(factor), camera)
        if count >= WANTED_LOCATIONS:
            return RegionFit(factor, geometry.scaled(factor), count)
    smallest = geometry.scaled(MIN_FACTOR)
    count = grid_locations(width_m, height_m, smallest, camera)
    if count >= MIN_LOCATIONS:
        return RegionFit(MIN_FACTOR, smallest, count)
    needed = reach_m(smallest, camera) + math.ceil(math.sqrt(MIN_LOCATIONS) - 1) * smallest.spacing_m
    raise InputError(source, f"the region is {width_m:.0f} x {height_m:.0f} m of valid ground: "
                             f"even views from {min(smallest.altitudes_m):.0f}-"
                             f"{max(smallest.altitudes_m):.0f} m fit only {count} locations, "
                             f"{MIN_LOCATIONS} are needed; an orthophoto of at least "
                             f"{needed:.0f} x {needed:.0f} m would do")


@dataclass(frozen=True)
class TrainingFit:
    batch_size: int
    epochs: int
    steps_per_epoch: int

    def describe(self, train_locations: int, preset_batch: int, preset_epochs: int) -> str:
        changes = []
        if self.batch_size != preset_batch:
            changes.append(f"batch {self.batch_size} pairs instead of {preset_batch}")
        if self.epochs != preset_epochs:
            changes.append(f"{self.epochs} epochs instead of {preset_epochs}")
        return (f"{train_locations} training locations, {self.steps_per_epoch} steps per epoch: "
                + ("; ".join(changes) if changes else "the preset's batch and epochs are kept"))


def fit_training(train_locations: int, batch_size: int, pairs_per_location: int, epochs: int,
                 *, source: str | os.PathLike | None = None, advice: str = "",
                 arguments: dict | None = None) -> TrainingFit:
    """Batch size and epochs for ``train_locations``: batches of at most the preset's size and
    small enough for STEPS_PER_EPOCH_WANTED steps (at least MIN_BATCH_LOCATIONS locations each);
    epochs raised towards MIN_STEPS optimiser steps, at most MAX_EPOCH_FACTOR times the
    preset's. InputError when not even one batch of MIN_BATCH_LOCATIONS fits; ``advice`` says
    what would help, naming ``arguments`` as :class:`InputError` placeholders."""
    if train_locations < MIN_BATCH_LOCATIONS:
        raise InputError(source, f"the split leaves {train_locations} training location(s); a "
                                 f"contrastive batch needs at least {MIN_BATCH_LOCATIONS}"
                                 + (f": {advice}" if advice else ""), arguments=arguments)
    preset_locations = max(1, batch_size // pairs_per_location)
    per_batch = min(preset_locations,
                    max(MIN_BATCH_LOCATIONS, train_locations // STEPS_PER_EPOCH_WANTED))
    steps = train_locations // per_batch
    wanted_epochs = math.ceil(MIN_STEPS / steps)
    return TrainingFit(batch_size=per_batch * pairs_per_location,
                       epochs=min(max(epochs, wanted_epochs), MAX_EPOCH_FACTOR * epochs),
                       steps_per_epoch=steps)


def with_geometry(preset: Preset, geometry: Geometry) -> Preset:
    """A copy of a dataclass preset with the geometry's fields."""
    return replace(preset, size_m=geometry.size_m, spacing_m=geometry.spacing_m,
                   altitudes_m=geometry.altitudes_m, jitter_m=geometry.jitter_m,
                   buffer_m=geometry.buffer_m)
