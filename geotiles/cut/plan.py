"""What a cut will do: its options, the location grid over the inputs, and the partition of the
grid into the chunks and work units that every way of running a cut shares."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pyproj import CRS, Transformer

from ..errors import InputError
from ..grid import LocationGrid, grid_over, region_crs, to_ground
from ..limits import MAX_GROUND_M, MAX_PLANNED_TILES, MAX_SCALES, MAX_TILE_PX
from ..outputs import free_disk_bytes
from ..raster import RasterSource, open_source, valid_pixel_bounds
from ..settings import check_settings, setting

# Disk estimate per tile pixel and per index row (JPEG at q95 of aerial imagery is ~0.3 B/px).
BYTES_PER_PIXEL = {"jpg": 0.5, "png": 3.0}
INDEX_BYTES_PER_TILE = 1024
# Target decoded-buffer side (in tile-resolution pixels) that sets how many locations a chunk has.
CHUNK_BUFFER_PX = 2048
# Largest side (in full-resolution source pixels) of a chunk's window, decoded at once in memory:
# 8192 px of 3 bands and a mask are 270 MB, which bounds the memory of a very fine raster.
CHUNK_SOURCE_PX = 8192
# Past this, the largest of 12 scales is 10^12 times the smallest: a typo, not a pyramid.
MAX_SCALE_RATIO = 10.0


@dataclass(frozen=True)
class CutOptions:
    """How rasters are cut: the grid, the tiles' ground sizes and pixels, which tiles are kept
    and how they are written. Out-of-range values are an :class:`InputError` on construction."""

    scales: int = setting(3, "Number of scales.", low=1, high=MAX_SCALES)
    spacing_m: float = setting(20.0, "Ground distance between neighbouring locations (DenseUAV: 20).",
                               unit="m", low=0, low_open=True, high=MAX_GROUND_M, flag="--spacing")
    # A footprint larger than the raster is refused by the plan, which says by how much.
    size_m: float = setting(100.0, "Ground footprint of the smallest scale.", unit="m", low=0,
                            low_open=True, high=10 * MAX_GROUND_M, flag="--size")
    scale_ratio: float = setting(1.2, "Footprint of scale s is size * ratio**s (DenseUAV's "
                                      "640:768:896 px crops: 1.2).", low=0, low_open=True,
                                 high=MAX_SCALE_RATIO)
    tile_px: int = setting(256, "Output image side.", unit="px", low=8, high=MAX_TILE_PX)
    nodata: float | None = setting(None, "Sample value that marks empty areas in files that "
                                         "carry no nodata tag (e.g. 0).")
    max_invalid: float = setting(0.01, "Skip a tile whose invalid share exceeds this fraction.",
                                 low=0, high=1, aliases=("--max-nodata",))
    image_format: str = setting("jpg", "Image file format of the tiles.", choices=("jpg", "png"),
                                flag="--format")
    quality: int = setting(95, "JPEG quality.", low=1, high=100)
    world_files: bool = setting(False, "Write a world file and a .aux.xml (the CRS) beside each "
                                       "tile, so that GDAL and QGIS open it georeferenced.")

    def __post_init__(self) -> None:
        check_settings(self)

    def footprint_m(self, scale: int) -> float:
        return self.size_m * self.scale_ratio**scale


@dataclass(frozen=True)
class SourcePlan:
    source: RasterSource
    ground_res_m: float  # size of one source pixel on the ground, near the region centre


@dataclass(frozen=True)
class Plan:
    options: CutOptions
    grid: LocationGrid
    sources: tuple[SourcePlan, ...]

    def chunks(self) -> list[np.ndarray]:
        """Square blocks of flat location indices, each decoded as one window per input."""
        extent_m = min(CHUNK_BUFFER_PX * self.options.size_m / self.options.tile_px,
                       CHUNK_SOURCE_PX * min(s.ground_res_m for s in self.sources))
        side = max(1, int((extent_m - self.options.footprint_m(self.options.scales - 1)) // self.grid.spacing) + 1)
        blocks = []
        for r0 in range(0, self.grid.rows, side):
            for c0 in range(0, self.grid.cols, side):
                rows = np.arange(r0, min(r0 + side, self.grid.rows))
                cols = np.arange(c0, min(c0 + side, self.grid.cols))
                blocks.append((rows[:, None] * self.grid.cols + cols[None, :]).ravel())
        return blocks


@dataclass(frozen=True, eq=False)
class WorkUnit:
    """The tiles at positions [start, stop) of chunk number ``chunk`` (``flat``, its locations):
    whole rows of it, cut as one task. A unit's tiles are the very bytes its whole chunk gives."""

    chunk: int
    flat: np.ndarray
    start: int
    stop: int

    @property
    def name(self) -> str:
        return f"c{self.chunk}-{self.start}-{self.stop}"


def work_units(plan: Plan, workers: int) -> list[WorkUnit]:
    """The plan's chunks as tasks for ``workers`` parallel workers that take the next task when
    they finish one: whole chunks, largest first, then the smallest ``workers`` chunks of at
    least ``workers`` rows, each split into ``workers`` bands of whole rows, so that the workers
    finish close together (9 whole chunks on 2 workers would cap the speed-up at 9 / 5 = 1.8).
    A band decodes only its rows of its chunk's window: splitting costs the overlap of one
    largest footprint."""
    chunks = plan.chunks()
    widths = [len(np.unique(flat % plan.grid.cols)) for flat in chunks]
    order = sorted(range(len(chunks)), key=lambda i: -len(chunks[i]))  # stable: neighbours stay near
    split = [i for i in order if len(chunks[i]) // widths[i] >= workers][-workers:] if workers > 1 else []
    units = [WorkUnit(i, chunks[i], 0, len(chunks[i])) for i in order if i not in split]
    for i in split:
        rows = len(chunks[i]) // widths[i]
        bounds = [round(rows * k / workers) * widths[i] for k in range(workers + 1)]
        units.extend(WorkUnit(i, chunks[i], a, b) for a, b in zip(bounds, bounds[1:]))
    return units


def ground_resolution(source: RasterSource, ground: CRS) -> float:
    """Geometric mean of a centre pixel's sides in ground metres (EPSG:3857 is not metres)."""
    with source.open() as dataset:
        cx, cy = dataset.width / 2, dataset.height / 2
        t = dataset.transform
        xs, ys = t @ (np.array([cx, cx + 1, cx]), np.array([cy, cy, cy + 1]))
        to_ground_xy = Transformer.from_crs(dataset.crs, ground, always_xy=True)
        gx, gy = to_ground_xy.transform(xs, ys)
    dx = math.hypot(gx[1] - gx[0], gy[1] - gy[0])
    dy = math.hypot(gx[2] - gx[0], gy[2] - gy[0])
    return math.sqrt(dx * dy)


def _labelled_sources(rasters: list[str | os.PathLike], nodata: float | None) -> list[RasterSource]:
    """The inputs opened, each with an epoch label of its own (a shared date gets the file's
    stem added); InputError for two that still share one."""
    sources = [open_source(path, nodata) for path in rasters]
    labels = [s.epoch for s in sources]
    sources = [
        RasterSource(s.path, f"{s.epoch}_{s.path.stem}", s.bands, s.nodata, s.scaling)
        if labels.count(s.epoch) > 1 and s.epoch != s.path.stem else s
        for s in sources
    ]
    epochs = [s.epoch for s in sources]
    if len(set(epochs)) != len(epochs):
        duplicate = next(s for s in sources if epochs.count(s.epoch) > 1)
        raise InputError(duplicate.path, f"another input has the same epoch label {duplicate.epoch!r}")
    return sources


def plan_cut(rasters: list[str | os.PathLike], options: CutOptions) -> Plan:
    """Check every input and lay the shared location grid over their valid data."""
    if not rasters:
        raise InputError(None, "no input raster")
    sources = _labelled_sources(rasters, options.nodata)
    pixel_bounds = []
    for source in sources:
        bounds = valid_pixel_bounds(source)
        if bounds is None:
            raise InputError(source.path, "the raster holds no valid data (all nodata or masked)")
        with source.open() as dataset:
            pixel_bounds.append((dataset.crs, bounds))
    ground = region_crs(pixel_bounds)
    smallest = options.footprint_m(0)
    ground_bounds = []
    for source, (crs, bounds) in zip(sources, pixel_bounds):
        gb = to_ground(crs, bounds, ground)
        width, height = gb[2] - gb[0], gb[3] - gb[1]
        if width < smallest or height < smallest:
            raise InputError(
                source.path,
                f"valid data spans {width:.1f} x {height:.1f} m on the ground, "
                f"smaller than one {smallest:g} m tile",
            )
        ground_bounds.append(gb)
    grid = grid_over(ground, ground_bounds, options.spacing_m, smallest)
    plans = tuple(SourcePlan(s, ground_resolution(s, ground)) for s in sources)
    return Plan(options, grid, plans)


def check_plan(plan: Plan, out: Path, *, force: bool = False) -> None:
    """Stop before any large allocation when the plan is past a sane size or the free disk."""
    options = plan.options
    tiles = plan.grid.size * options.scales * len(plan.sources)
    per_tile = options.tile_px**2 * (BYTES_PER_PIXEL[options.image_format])
    needed = tiles * (per_tile + INDEX_BYTES_PER_TILE)
    summary = (f"the plan is {plan.grid.rows} x {plan.grid.cols} locations, up to {tiles:,} tiles, "
               f"about {needed / 1e9:.1f} GB")
    if force:
        return
    if tiles > MAX_PLANNED_TILES:
        raise InputError(out, f"{summary}: more than {MAX_PLANNED_TILES:,} tiles; raise "
                              "{spacing_m} or lower {scales}, or pass {force} if you mean it",
                         arguments={"spacing_m": "spacing_m", "scales": "scales",
                                    "force": "force=True"})
    free = free_disk_bytes(out)
    if needed > free:
        raise InputError(out, f"{summary}, and {free / 1e9:.1f} GB are free there; "
                              "free space, lower {tile_px}, or pass {force}",
                         arguments={"tile_px": "tile_px", "force": "force=True"})
