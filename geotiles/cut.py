"""Cutting rasters into multi-scale, north-up, ground-sized tiles around grid locations.

How it stays fast and bounded in memory: locations are processed in square chunks. For each
chunk and input, the window of the raster that covers all the chunk's tiles is decoded once at
full resolution and box-averaged per scale (OpenCV) to about the tile resolution; a file with
overviews is read decimated by GDAL instead. Each tile is rendered from that in-memory buffer:
the map from tile pixels to buffer pixels is fitted per tile by an affine (exact CRS transforms
on a 3 x 3 lattice) and resampled bilinearly on uint8 by OpenCV, with GDAL's warper for a tile
whose map is not affine to within AFFINE_TOLERANCE_PX. A naive cutter reads and resamples the
full-resolution window of every tile separately; neighbouring tiles overlap many times over at
a 20 m spacing, so that work is repeated many times (see benchmarks/bench_cut.py, which also
prints where the time goes, against the floor of decoding once and encoding once).

Parallel runs (``--workers N``, and the tasks of ``--dask``, geotiles.cut_dask) share one
partition of the chunks into work units (:func:`work_units`); a unit that is a band of rows of a
chunk gives the very bytes the whole chunk gives, so the output never depends on the partition.

Outputs are built in a staging directory unique to the run, beside the target, under the target's
lock, and renamed into place at the end (geotiles.outputs), so an interrupted run never leaves a
directory that looks finished and two runs to one target never share a staging folder.
"""

from __future__ import annotations

import importlib
import io
import math
import os
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import ExitStack, contextmanager
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path
from xml.sax.saxutils import escape

import cv2
import numpy as np
from PIL import Image
from pyproj import Transformer
import rasterio
from rasterio.enums import Resampling
from rasterio.transform import Affine
from rasterio.transform import from_origin
from rasterio.warp import reproject, transform_bounds
from rasterio.windows import Window, from_bounds
import shapely
from tqdm import tqdm

from . import __version__
from .buffers import release, reused
from .errors import InputError, describe_failure
from .grid import LocationGrid, grid_over, region_crs, to_ground
from .limits import MAX_PLANNED_TILES, MAX_SCALES, MAX_TILE_PX
from .outputs import check_destination, free_disk_bytes, staged_folder
from .raster import RasterSource, all_valid, open_source, valid_pixel_bounds
from .timing import StageTimes

# Disk estimate per tile pixel and per index row (JPEG at q95 of aerial imagery is ~0.3 B/px).
BYTES_PER_PIXEL = {"jpg": 0.5, "png": 3.0}
INDEX_BYTES_PER_TILE = 1024
# Target decoded-buffer side (in tile-resolution pixels) that sets how many locations a chunk has.
CHUNK_BUFFER_PX = 2048
# Largest side (in full-resolution source pixels) of a chunk's window, decoded at once in memory:
# 8192 px of 3 bands and a mask are 270 MB, which bounds the memory of a very fine raster.
CHUNK_SOURCE_PX = 8192
# GDAL's block cache per process: it keeps the blocks that the windows of neighbouring chunks
# share, and serves the scales of one chunk from one decode in a file with overviews.
GDAL_CACHE_BYTES = 256 * 1024 * 1024  # rasterio passes a bare number to GDAL as bytes


@dataclass(frozen=True)
class CutOptions:
    scales: int = 3
    spacing: float = 20.0
    size: float = 100.0
    scale_ratio: float = 1.2
    tile_px: int = 256
    nodata: float | None = None
    max_nodata: float = 0.01
    image_format: str = "jpg"
    quality: int = 95
    world_files: bool = False  # a world file and a .aux.xml (CRS) beside each tile, for GIS

    def footprint_m(self, scale: int) -> float:
        return self.size * self.scale_ratio**scale

    def check(self) -> None:
        numbers = (self.spacing, self.size, self.scale_ratio, self.max_nodata)
        if not all(math.isfinite(v) for v in numbers) or (
                self.nodata is not None and not math.isfinite(self.nodata)):
            raise ValueError("spacing, size, scale ratio, nodata and max_nodata must be finite")
        if self.scales < 1 or self.spacing <= 0 or self.size <= 0 or self.scale_ratio <= 0:
            raise ValueError("scales, spacing, size and scale ratio must be positive")
        if not 1 <= self.scales <= MAX_SCALES:
            raise ValueError(f"scales must be 1 to {MAX_SCALES}")
        if not 8 <= self.tile_px <= MAX_TILE_PX:
            raise ValueError(f"tile_px must be 8 to {MAX_TILE_PX}")
        if not 0 <= self.max_nodata <= 1:
            raise ValueError("max_nodata is a fraction in [0, 1]")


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
        extent_m = min(CHUNK_BUFFER_PX * self.options.size / self.options.tile_px,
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


def ground_resolution(source: RasterSource, ground) -> float:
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


def plan_cut(rasters: list[str | os.PathLike], options: CutOptions) -> Plan:
    """Check every input and lay the shared location grid over their valid data."""
    options.check()
    if not rasters:
        raise ValueError("no input raster")
    sources = [open_source(path, options.nodata) for path in rasters]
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
    grid = grid_over(ground, ground_bounds, options.spacing, smallest)
    plans = tuple(SourcePlan(s, ground_resolution(s, ground)) for s in sources)
    return Plan(options, grid, plans)


def tile_path(epoch: str, scale: int, location_id: str, image_format: str) -> str:
    return f"satellite/{epoch}/s{scale}/{location_id}.{image_format}"


def _pixel_window(window: Window, full: Window) -> Window | None:
    """The window grown to whole pixels and clipped to the raster, or None outside it."""
    col0 = max(0, math.floor(window.col_off))
    row0 = max(0, math.floor(window.row_off))
    col1 = min(full.width, math.ceil(window.col_off + window.width))
    row1 = min(full.height, math.ceil(window.row_off + window.height))
    if col1 <= col0 or row1 <= row0:
        return None
    return Window(col0, row0, col1 - col0, row1 - row0)


def _whole_blocks(start: int, stop: int, factor: int, limit: int) -> tuple[int, int]:
    """[start, stop) grown evenly on both sides, within [0, limit), to a multiple of ``factor``
    where the raster allows: OpenCV's box average is then exact and several times faster."""
    length = -(-(stop - start) // factor) * factor
    if length > limit:
        return start, stop
    start = min(max(0, start - (length - (stop - start)) // 2), limit - length)
    return start, start + length


def _scale_windows(dataset, grid, source_plan: SourcePlan, options: CutOptions, xs, ys):
    """Per scale, (pixel window covering the chunk's tiles, decimation factor) or None outside."""
    full = Window(0, 0, dataset.width, dataset.height)
    windows = []
    for scale in range(options.scales):
        footprint = options.footprint_m(scale)
        half = footprint / 2 + 2 * source_plan.ground_res_m
        bounds = transform_bounds(
            grid.crs, dataset.crs, xs.min() - half, ys.min() - half,
            xs.max() + half, ys.max() + half, densify_pts=21,
        )
        window = _pixel_window(from_bounds(*bounds, transform=dataset.transform), full)
        factor = max(1, int(footprint / options.tile_px / source_plan.ground_res_m))
        windows.append(None if window is None else (window, factor))
    return windows


def _interleaved(bands, valid: np.ndarray | None, source: RasterSource, key=None) -> np.ndarray:
    """Rows x cols x (colour bands + a 0/255 validity band), uint8, from raw sample planes; with
    a ``key``, in memory kept under it (geotiles.buffers).

    OpenCV interleaves ten times faster than numpy's dstack."""
    shape = bands[0].shape
    if valid is None:
        mask = np.full(shape, 255, np.uint8) if key is None else reused((key, "mask"), shape, np.uint8)
        mask.fill(255)
    else:
        mask = np.where(valid > 0, 255, 0).astype(np.uint8)
    out = None if key is None else reused((key, "interleaved"), (*shape, len(bands) + 1), np.uint8)
    return cv2.merge([*(source.scaling.apply(band) for band in bands), mask], dst=out)


def _read_decimated(dataset, source: RasterSource, window: Window, factor: int):
    """The window decimated by ``factor`` by GDAL (average; the mask nearest), from the file's
    overviews where it has them, as an interleaved buffer with its transform."""
    shape = (max(1, math.ceil(window.height / factor)), max(1, math.ceil(window.width / factor)))
    data = dataset.read(
        list(source.bands), window=window, out_shape=(len(source.bands), *shape),
        resampling=Resampling.average if factor > 1 else Resampling.nearest,
    )
    valid = dataset.dataset_mask(window=window, out_shape=shape, resampling=Resampling.nearest)
    transform = dataset.window_transform(window) @ Affine.scale(
        window.width / shape[1], window.height / shape[0]
    )
    return _interleaved(data, valid, source), transform


def _decimate(samples, valid, outer: Window, window: Window, factor: int, source: RasterSource, dataset,
              key=None):
    """The part ``window`` of a full-resolution read over ``outer``, box-averaged by ``factor``
    as GDAL's average resampling does (validity: nearest, as GDAL's mask decimation), as an
    interleaved buffer with its transform; with a ``key``, in memory kept under it."""
    rows = slice(window.row_off - outer.row_off, window.row_off - outer.row_off + window.height)
    cols = slice(window.col_off - outer.col_off, window.col_off - outer.col_off + window.width)
    height, width = -(-window.height // factor), -(-window.width // factor)
    bands = [
        band[rows, cols] if factor == 1 else cv2.resize(
            band[rows, cols], (width, height), interpolation=cv2.INTER_AREA,
            dst=None if key is None else reused((key, "band", i), (height, width), band.dtype))
        for i, band in enumerate(samples)
    ]
    if valid is not None:  # the source pixel under each output pixel's centre
        pick_rows = rows.start + ((np.arange(height) + 0.5) * window.height / height).astype(int)
        pick_cols = cols.start + ((np.arange(width) + 0.5) * window.width / width).astype(int)
        valid = valid[np.ix_(pick_rows, pick_cols)]
    return _interleaved(bands, valid, source, key), _decimated_transform(dataset, window, height, width)


def _decimated_transform(dataset, window: Window, height: int, width: int) -> Affine:
    """The transform of ``window`` decimated to ``height`` x ``width`` pixels."""
    return dataset.window_transform(window) @ Affine.scale(window.width / width, window.height / height)


def _band_rows(window: Window, factor: int, needed: Window) -> tuple[int, int]:
    """The rows [first, stop) of the decimated buffer of ``window`` that cover ``needed`` (the
    window of a band's tiles), in whole decimation blocks of ``window``'s own lattice, so that
    they hold the same values as the whole window decimated. A window that is not whole blocks
    (no room to grow it) is decimated whole."""
    height = -(-window.height // factor)
    if window.height % factor or window.width % factor:
        return 0, height
    first = max(0, (needed.row_off - window.row_off) // factor)
    stop = min(height, -(-(needed.row_off + needed.height - window.row_off) // factor))
    return first, max(first, stop)


def _scale_buffers(dataset, source: RasterSource, windows, times: StageTimes, needed=None):
    """(scale, interleaved buffer, its transform, its filled rows) for each scale with a window.

    A file with overviews is read decimated by GDAL, once per scale, from the overview it picks
    (less to decode than full resolution). Any other file is decoded once over the union of the
    scales' windows, each grown to whole decimation blocks, and decimated in memory per scale:
    GDAL would decode the window again per scale once it outgrows its block cache, and its
    averaging costs more than the decoding.

    ``needed``, per scale, the windows that a band of the chunk's tiles needs: then only the rows
    of whole decimation blocks that cover them are decoded and decimated (the rest of the buffer
    is zero), in the same lattice, so the band's tiles come out as the whole chunk's do.
    """
    if dataset.overviews(source.bands[0]):  # GDAL's decimation depends on the window: read it whole
        for scale, planned in enumerate(windows):
            if planned is not None:
                with times.stage("read"):
                    buffer, transform = _read_decimated(dataset, source, *planned)
                yield scale, buffer, transform, (0, buffer.shape[0])
        return
    grown = {}
    for scale, planned in enumerate(windows):
        if planned is not None:
            window, factor = planned
            col0, col1 = _whole_blocks(window.col_off, window.col_off + window.width, factor, dataset.width)
            row0, row1 = _whole_blocks(window.row_off, window.row_off + window.height, factor, dataset.height)
            whole = Window(col0, row0, col1 - col0, row1 - row0)
            rows = (0, -(-whole.height // factor))
            if needed is not None:
                band = needed[scale][0] if needed[scale] is not None else None
                rows = _band_rows(whole, factor, band) if band is not None else (0, 0)
            part = whole
            if rows != (0, -(-whole.height // factor)):
                part = Window(col0, row0 + rows[0] * factor, whole.width, (rows[1] - rows[0]) * factor)
            grown[scale] = (whole, part, factor, rows)
    parts = [part for _, part, _, _ in grown.values() if part.height > 0]
    if parts:
        col0 = min(w.col_off for w in parts)
        row0 = min(w.row_off for w in parts)
        outer = Window(col0, row0, max(w.col_off + w.width for w in parts) - col0,
                       max(w.row_off + w.height for w in parts) - row0)
        with times.stage("read"):
            # into kept memory: fresh arrays of this size cost their page faults every chunk
            samples = dataset.read(list(source.bands), window=outer, out=reused(
                "samples", (len(source.bands), outer.height, outer.width), dataset.dtypes[source.bands[0] - 1]))
            valid = None if all_valid(dataset) else dataset.dataset_mask(window=outer)
    for scale, (whole, part, factor, rows) in grown.items():
        with times.stage("decimate"):
            if part is whole:
                buffer, transform = _decimate(samples, valid, outer, whole, factor, source, dataset, key=scale)
            else:  # a band: its rows of the whole window's buffer, the rest zero (invalid)
                shape = (-(-whole.height // factor), -(-whole.width // factor), len(source.bands) + 1)
                buffer = reused((scale, "band buffer"), shape, np.uint8)
                buffer.fill(0)
                if part.height > 0:
                    buffer[rows[0]:rows[1]] = _decimate(samples, valid, outer, part, factor, source, dataset, key=scale)[0]
                transform = _decimated_transform(dataset, whole, shape[0], shape[1])
        yield scale, buffer, transform, rows


def tile_affines(ground_crs, src_crs, buffer_transform, xs, ys, footprint, tile_px):
    """Per tile, the affine map from tile pixel coordinates to buffer pixel coordinates.

    The exact map (ground CRS -> raster CRS -> buffer pixels) is evaluated with pyproj on a 3 x 3
    lattice over each tile and fitted by least squares; over one tile it is affine to far below
    a pixel for any CRS in practice, and the returned residual (buffer pixels) lets the caller
    check that. Coefficients are in PIL's AFFINE order; both sides use continuous coordinates
    whose pixel centres lie at +0.5.
    """
    lattice = np.array([0.0, tile_px / 2, tile_px])
    u, v = [a.ravel() for a in np.meshgrid(lattice, lattice)]
    gsd = footprint / tile_px
    gx = (xs[:, None] - footprint / 2) + u[None, :] * gsd
    gy = (ys[:, None] + footprint / 2) - v[None, :] * gsd
    sx, sy = Transformer.from_crs(ground_crs, src_crs, always_xy=True).transform(gx, gy)
    col, row = ~buffer_transform @ (sx, sy)
    design = np.stack([u, v, np.ones_like(u)], axis=1)  # (9, 3)
    solve, *_ = np.linalg.lstsq(design, np.concatenate([col, row]).T, rcond=None)
    coeffs = np.concatenate([solve[:, : len(xs)].T, solve[:, len(xs):].T], axis=1)  # (N, 6)
    fitted_col = design @ solve[:, : len(xs)]
    fitted_row = design @ solve[:, len(xs):]
    residual = np.maximum(np.abs(fitted_col - col.T).max(axis=0), np.abs(fitted_row - row.T).max(axis=0))
    return coeffs, residual


def warp_tile(stack, src_transform, src_crs, ground_crs, x, y, footprint, tile_px):
    """One north-up ground square centred on (x, y) warped by GDAL: exact for any CRS, slower.

    ``stack`` is bands-first, and so is the result."""
    out = np.zeros((stack.shape[0], tile_px, tile_px), dtype=stack.dtype)
    gsd = footprint / tile_px
    reproject(
        source=stack, destination=out, src_transform=src_transform, src_crs=src_crs,
        dst_transform=from_origin(x - footprint / 2, y + footprint / 2, gsd, gsd),
        dst_crs=ground_crs, resampling=Resampling.bilinear, src_nodata=None, dst_nodata=None,
    )
    return out


def opencv_matrices(coeffs: np.ndarray) -> np.ndarray:
    """Per tile, the 2 x 3 matrix that OpenCV's inverse-map warp takes for PIL-order ``coeffs``.

    OpenCV samples with pixel centres at whole coordinates, the fit with centres at +0.5 on both
    sides, hence the half-pixel terms."""
    a, b, c, d, e, f = coeffs.T
    return np.stack([np.stack([a, b, c + (a + b) / 2 - 0.5], axis=1),
                     np.stack([d, e, f + (d + e) / 2 - 0.5], axis=1)], axis=1)


def render_tile(buffer: np.ndarray, matrix: np.ndarray, tile_px: int, out: np.ndarray | None = None) -> np.ndarray:
    """Bilinear affine resampling of an interleaved uint8 buffer (outside it: 0, so invalid),
    by one of :func:`opencv_matrices`, into ``out`` if given.

    OpenCV's fixed-point bilinear places samples to 1/32 pixel and rounds once to uint8.
    """
    return cv2.warpAffine(
        buffer, matrix, (tile_px, tile_px), dst=out, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_CONSTANT, borderValue=0,
    ).reshape(tile_px, tile_px, buffer.shape[2])


def _surely_valid(buffer: np.ndarray, coeffs: np.ndarray, tile_px: int) -> np.ndarray:
    """Per tile, whether its affine rendering is valid everywhere without looking: the buffer is
    valid everywhere and every sample lies a pixel inside it, so that each bilinear validity is
    exactly 255 (OpenCV's weights sum to one exactly). Saves averaging most tiles' validity."""
    height, width = buffer.shape[:2]
    if cv2.minMaxLoc(cv2.extractChannel(buffer, buffer.shape[2] - 1))[0] < 255:
        return np.zeros(len(coeffs), bool)
    centres = np.array([0.5, tile_px - 0.5])  # the outermost tile pixel centres
    u, v = (grid.ravel() for grid in np.meshgrid(centres, centres))
    a, b, c, d, e, f = (column[:, None] for column in coeffs.T)
    col = a * u + b * v + c - 0.5  # buffer coordinates with pixel centres at whole numbers
    row = d * u + e * v + f - 0.5
    return (col.min(axis=1) >= 1) & (col.max(axis=1) <= width - 2) & (row.min(axis=1) >= 1) & (row.max(axis=1) <= height - 2)


def _write_file(path: str, data: bytes) -> None:
    """``data`` as the whole of a new file (as Path.write_bytes, without its per-call overhead,
    which is a tenth of a tile's write)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
    finally:
        os.close(fd)


def _colour(tile: np.ndarray) -> np.ndarray:
    """The colour bands of a tile with its validity band last, contiguous (rows x cols x bands).

    OpenCV copies the channels out in microseconds; a numpy copy of that strided view takes
    longer than encoding the tile.
    """
    if tile.shape[2] == 4:
        return cv2.cvtColor(tile, cv2.COLOR_RGBA2RGB)
    return cv2.extractChannel(tile, 0)[..., None]


def _jpeg(bgr_or_grey: np.ndarray, quality: int) -> bytes:
    ok, encoded = cv2.imencode(".jpg", bgr_or_grey, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("OpenCV could not encode a tile as JPEG")
    return encoded.tobytes()


def encode_tile(tile: np.ndarray, image_format: str, quality: int) -> bytes:
    """A rendered tile (its colour bands, then its validity band) as image file bytes, as
    :func:`encode_image` of its colour bands."""
    if image_format == "jpg" and tile.shape[2] == 4:
        return _jpeg(cv2.cvtColor(tile, cv2.COLOR_RGBA2BGR), quality)  # one copy: reorder, drop
    return encode_image(_colour(tile), image_format, quality)


def encode_image(pixels: np.ndarray, image_format: str, quality: int) -> bytes:
    """Rows x cols x bands uint8 to image file bytes; deterministic bytes for the same pixels.

    JPEG goes through OpenCV's libjpeg-turbo: with the pinned versions it writes the very bytes
    Pillow writes (checked on 579 tiles), in three quarters of the time.
    """
    if image_format == "jpg":
        return _jpeg(cv2.cvtColor(pixels, cv2.COLOR_RGB2BGR) if pixels.shape[2] == 3 else pixels, quality)
    image = Image.fromarray(pixels[..., 0] if pixels.shape[2] == 1 else pixels)
    encoded = io.BytesIO()
    image.save(encoded, "PNG")
    return encoded.getvalue()


# Largest deviation (in buffer pixels) of the true map from its affine fit that is rendered by
# the affine resampler; beyond it a tile goes through GDAL's exact warper.
AFFINE_TOLERANCE_PX = 0.05


# While a cut runs, its datasets stay open from one chunk to the next (in a worker process, until
# it exits): GDAL drops a dataset's cached blocks when it is closed, and a chunk shares the blocks
# under its overlap with the chunk before. Per thread, as GDAL handles are.
_kept_open = threading.local()


@contextmanager
def _keeping_datasets_open():
    with ExitStack() as closers:
        _kept_open.datasets = (closers, {})
        try:
            yield
        finally:
            del _kept_open.datasets
            release()


def _keep_datasets_open_in_worker() -> None:
    _kept_open.datasets = (ExitStack(), {})


def keep_datasets_open_for(key) -> None:
    """In a long-lived worker thread (a Dask worker's), keep datasets open from one task of a
    cut (``key``) to the next; a task of another cut closes them first, so a file replaced since
    is opened afresh. The thread's working arrays (geotiles.buffers, a few hundred MB, as much
    as the GDAL block cache) are kept alike, until a task of another cut or the worker's end."""
    if getattr(_kept_open, "key", None) != key:
        kept = getattr(_kept_open, "datasets", None)
        if kept is not None:
            kept[0].close()
        release()  # and its working arrays: another cut may want other sizes
        _keep_datasets_open_in_worker()
        _kept_open.key = key


def _dataset(source: RasterSource, closers: ExitStack):
    """The source opened, until ``closers`` closes, or longer within _keeping_datasets_open."""
    kept = getattr(_kept_open, "datasets", None)
    if kept is None:
        return closers.enter_context(source.open())
    kept_closers, datasets = kept
    if source not in datasets:
        datasets[source] = kept_closers.enter_context(source.open())
    return datasets[source]


def cut_chunk(plan: Plan, flat: np.ndarray, staging: Path, start: int = 0, stop: int | None = None):
    """Cut the tiles at positions [start, stop) of one chunk (``flat``, its locations): all of
    them by default, or a band of whole rows (a WorkUnit).

    Returns (location, source, scale, nodata_fraction) of the tiles kept and the seconds spent
    per stage (read, decimate, resample, encode, write).
    """
    options, grid = plan.options, plan.grid
    stop = len(flat) if stop is None else stop
    if start >= stop:
        return [], {}
    band = (start, stop) != (0, len(flat))
    xs, ys = grid.xy(flat)
    ids = grid.location_ids(flat)
    n = options.tile_px
    times = StageTimes()
    clock = time.perf_counter
    kept = []
    with ExitStack() as closers:
        if getattr(_kept_open, "datasets", None) is None:
            closers.callback(release)  # a lone chunk keeps no working arrays after it
        for source_index, source_plan in enumerate(plan.sources):
            source = source_plan.source
            dataset = _dataset(source, closers)
            windows = _scale_windows(dataset, grid, source_plan, options, xs, ys)
            if not any(windows):
                continue
            needed = _scale_windows(dataset, grid, source_plan, options, xs[start:stop], ys[start:stop]) if band else None
            for scale, buffer, transform, rows in _scale_buffers(dataset, source, windows, times, needed):
                footprint = options.footprint_m(scale)
                with times.stage("resample"):
                    # Fitted over the whole chunk, against the whole chunk's buffer, whatever
                    # part of it is cut: the same numbers give the same bytes.
                    coeffs, residual = tile_affines(grid.crs, dataset.crs, transform, xs, ys, footprint, n)
                    matrices = opencv_matrices(coeffs)
                    affine = residual <= AFFINE_TOLERANCE_PX
                    filled = coeffs.copy()
                    filled[:, 5] -= rows[0]  # the same maps into the filled rows only
                    checked = ~(_surely_valid(buffer[rows[0]:rows[1]], filled, n) & affine)
                    rendered = reused("tile", (n, n, buffer.shape[2]), np.uint8)
                planar = None  # bands-first copy for GDAL's warper, made if a tile needs it
                (staging / tile_path(source.epoch, scale, ids[0], options.image_format)).parent.mkdir(
                    parents=True, exist_ok=True)
                root = str(staging)
                # Per-tile stages are summed by hand: three context managers per tile cost about
                # 1 % of the cut (cProfile of one chunk).
                resample = encode = write = 0.0
                for k in range(start, stop):
                    began = clock()
                    if affine[k]:
                        tile = render_tile(buffer, matrices[k], n, rendered)
                    else:
                        if planar is None:
                            planar = np.ascontiguousarray(np.moveaxis(buffer, -1, 0))
                        tile = np.moveaxis(warp_tile(planar, transform, dataset.crs, grid.crs,
                                                     xs[k], ys[k], footprint, n), 0, -1)
                    invalid = 1.0 - cv2.mean(tile)[tile.shape[2] - 1] / 255.0 if checked[k] else 0.0
                    if invalid > options.max_nodata + 1e-6:
                        resample += clock() - began
                        continue
                    if invalid > 1e-6:  # invalid pixels are black
                        tile = np.where(tile[..., -1:] >= 128, tile, 0).astype(np.uint8)
                    rendered_at = clock()
                    encoded = encode_tile(tile, options.image_format, options.quality)
                    encoded_at = clock()
                    _write_file(os.path.join(root, tile_path(source.epoch, scale, ids[k], options.image_format)),
                                encoded)
                    written_at = clock()
                    resample += rendered_at - began
                    encode += encoded_at - rendered_at
                    write += written_at - encoded_at
                    kept.append((int(flat[k]), source_index, scale, round(invalid, 6)))
                times.add({"resample": resample, "encode": encode, "write": write})
    return kept, dict(times.seconds)


def _run_unit(plan: Plan, unit: WorkUnit, staging: Path):
    """Cut one work unit on one core: returns (locations done, tiles kept, seconds per stage)."""
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)  # one worker, one core: --workers is the parallelism
    failure = None
    try:
        with rasterio.Env(GDAL_CACHEMAX=GDAL_CACHE_BYTES):  # worker processes start with GDAL's default
            kept, seconds = cut_chunk(plan, unit.flat, staging, unit.start, unit.stop)
    except Exception as exc:
        # GDAL's message, which names the file, lives in the exception chain, which pickling
        # to the parent process drops: word it here.
        message = describe_failure(exc)
        if message is None:
            raise
        failure = InputError(None, message)
    finally:
        cv2.setNumThreads(threads)
    if failure is not None:
        # Raised outside the handler, so without a chain: Dask pickles an exception's chain,
        # and rasterio's errors do not unpickle (the client would get a bare Exception).
        raise failure
    return unit.stop - unit.start, kept, seconds


def cut(rasters, out, options: CutOptions = CutOptions(), *, workers: int = 1,
        overwrite: bool = False, force: bool = False, progress: bool = False,
        times: StageTimes | None = None) -> Path:
    """Cut ``rasters`` (epochs of one area) into tiles under ``out`` with ``out/index.gpkg``.

    :func:`geotiles.cut_dask.cut_on_dask` runs the same work units on a Dask cluster instead of
    ``workers`` local processes.

    ``force`` lets a plan past :data:`MAX_PLANNED_TILES` or the estimated free disk go ahead.
    ``times``, when given, collects the seconds spent per stage, summed over worker processes.
    """
    out = Path(out)
    with rasterio.Env(GDAL_CACHEMAX=GDAL_CACHE_BYTES):
        return _cut(list(rasters), out, options, workers, overwrite, force, progress,
                    times or StageTimes())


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
        raise InputError(out, f"{summary}: more than {MAX_PLANNED_TILES:,} tiles; raise --spacing "
                              "or lower --scales, or pass --force if you mean it")
    free = free_disk_bytes(out)
    if needed > free:
        raise InputError(out, f"{summary}, and {free / 1e9:.1f} GB are free there; "
                              "free space, lower --tile-px, or pass --force")


def _cut(rasters, out: Path, options: CutOptions, workers: int, overwrite: bool, force: bool,
         progress: bool, times: StageTimes) -> Path:
    check_destination(out, rasters, overwrite=overwrite)  # before minutes of planning
    with times.stage("plan"):
        plan = plan_cut(rasters, options)
    check_plan(plan, out, force=force)
    with staged_folder(out, "geotiles cut", rasters, overwrite=overwrite) as staging:
        kept = _execute(plan, staging, workers, progress, times)
        finish_cut(plan, kept, staging, out, times)
    from .index import INDEX_FILE  # imported late, as in _write_cut_index
    return Path(os.path.abspath(out)) / INDEX_FILE


def finish_cut(plan: Plan, kept, staging: Path, out: Path, times: StageTimes) -> None:
    """The index (and world files) of the sorted ``kept`` rows of a cut into ``staging``."""
    if not kept:
        raise InputError(
            plan.sources[0].source.path if len(plan.sources) == 1 else out,
            f"no tile has at most {plan.options.max_nodata:g} of nodata; nothing to index",
        )
    with times.stage("index"):
        _write_cut_index(plan, kept, staging)
        if plan.options.world_files:
            write_world_files(plan, kept, staging)


def import_index_meanwhile() -> None:
    """Import the index writer (geopandas and pandas, about 0.9 s) in a thread, for a process
    that waits while others cut: the index stage then does not wait for the import."""
    name = f"{__package__}.index"
    if name not in sys.modules:
        threading.Thread(target=importlib.import_module, args=(name,), daemon=True).start()


def _execute(plan: Plan, staging: Path, workers: int, progress: bool, times: StageTimes):
    units = work_units(plan, workers)
    kept: list[tuple[int, int, int, float]] = []
    bar = tqdm(total=plan.grid.size, unit="loc", desc="cut", disable=not progress)
    with bar:
        if workers == 1:
            with _keeping_datasets_open():
                for unit in units:
                    done, rows, seconds = _run_unit(plan, unit, staging)
                    kept.extend(rows)
                    times.add(seconds)
                    bar.update(done)
        else:
            context = get_context("spawn")
            with ProcessPoolExecutor(workers, mp_context=context, initializer=_keep_datasets_open_in_worker) as pool:
                # One unit at a time, in order: a worker takes the next when it is done.
                futures = [pool.submit(_run_unit, plan, unit, staging) for unit in units]
                import_index_meanwhile()
                for future in as_completed(futures):
                    done, rows, seconds = future.result()
                    kept.extend(rows)
                    times.add(seconds)
                    bar.update(done)
    kept.sort()
    return kept


def world_file_suffix(image_format: str) -> str:
    """GDAL's world-file name for an image: first and last letters of its suffix, then 'w'."""
    return f".{image_format[0]}{image_format[-1]}w"


def write_world_files(plan: Plan, kept, staging: Path) -> None:
    """Beside each tile, the world file of its north-up square in the grid's ground CRS and a
    GDAL ``.aux.xml`` holding that CRS, so GDAL and QGIS open the tile georeferenced.

    A tile covers ``[x - half, x + half] x [y - half, y + half]`` of the ground CRS with square
    pixels; a world file names the centre of the upper-left pixel.
    """
    options, grid = plan.options, plan.grid
    aux = f'<PAMDataset>\n  <SRS dataAxisToSRSAxisMapping="1,2">{escape(grid.crs_wkt)}</SRS>\n</PAMDataset>\n'
    ids = grid.location_ids(np.array([k[0] for k in kept]))
    for (flat, source_index, scale, _), location_id in zip(kept, ids):
        x, y = grid.xy(flat)
        half = options.footprint_m(scale) / 2
        gsd = 2 * half / options.tile_px
        image = staging / tile_path(plan.sources[source_index].source.epoch, scale, location_id,
                                    options.image_format)
        lines = [gsd, 0.0, 0.0, -gsd, float(x) - half + gsd / 2, float(y) + half - gsd / 2]
        image.with_suffix(world_file_suffix(options.image_format)).write_text(
            "".join(f"{value:.10f}\n" for value in lines))
        image.with_name(image.name + ".aux.xml").write_text(aux)


def _write_cut_index(plan: Plan, kept, staging: Path) -> None:
    # Imported here: the worker processes, which import this module, need none of geopandas
    # (0.5 s and 150 MB each).
    import pandas as pd

    from .index import make_locations, make_tiles, write_index

    options, grid = plan.options, plan.grid
    flat = np.array([k[0] for k in kept])
    source_index = np.array([k[1] for k in kept])
    scale = np.array([k[2] for k in kept])
    x, y = grid.xy(flat)
    ids = grid.location_ids(flat)
    lon, lat = grid.lonlat(x, y)
    half = np.array([options.footprint_m(s) / 2 for s in range(options.scales)])[scale]
    corner_x = np.stack([x - half, x + half, x + half, x - half], axis=1)
    corner_y = np.stack([y + half, y + half, y - half, y - half], axis=1)
    corner_lon, corner_lat = grid.lonlat(corner_x, corner_y)
    epochs = [plan.sources[i].source.epoch for i in source_index]
    scales = scale.tolist()
    # Column by column, footprints in one call: a dict and a Polygon per tile took 1.2 s of
    # the 2 s that indexing 26,543 tiles did.
    frame = pd.DataFrame({
        "tile_id": [f"{i}_s{s}_{e}" for i, s, e in zip(ids, scales, epochs)],
        "location_id": ids,
        "platform": "satellite",
        "scale": scales,
        "epoch": epochs,
        "gsd_m": 2 * half / options.tile_px,
        "lon": lon,
        "lat": lat,
        "nodata_fraction": [k[3] for k in kept],
        "location": [tile_path(e, s, i, options.image_format) for i, s, e in zip(ids, scales, epochs)],
    })
    footprints = shapely.polygons(np.stack([corner_lon, corner_lat], axis=-1))
    unique_flat, first = np.unique(flat, return_index=True)
    locations = make_locations([ids[i] for i in first], lon[first], lat[first])
    meta = {
        "geotiles_version": __version__,
        "made_by": "geotiles cut",
        "ground_crs": grid.crs_wkt,
        "grid": {"origin_x": grid.origin_x, "origin_y": grid.origin_y, "spacing": grid.spacing,
                 "rows": grid.rows, "cols": grid.cols},
        "options": asdict(options),
        "inputs": [
            {"path": str(p.source.path.resolve()), "epoch": p.source.epoch, "bands": list(p.source.bands),
             "scaling": [p.source.scaling.low, p.source.scaling.high], "ground_res_m": p.ground_res_m}
            for p in plan.sources
        ],
    }
    write_index(staging, locations, make_tiles(frame, footprints), meta)
