"""Cutting rasters into multi-scale, north-up, ground-sized tiles around grid locations.

How it stays fast and bounded in memory: locations are processed in square chunks. For each
chunk, input and scale, the window of the raster that covers all the chunk's tiles is read once,
already decimated to about the tile resolution (GDAL uses overviews when the file has them), and
each tile is rendered from that in-memory buffer: the map from tile pixels to buffer pixels is
fitted per tile by an affine (exact CRS transforms on a 3 x 3 lattice) and resampled by PIL, with
GDAL's warper for a tile whose map is not affine to within AFFINE_TOLERANCE_PX. A naive cutter reads and
resamples the full-resolution window of every tile separately; neighbouring tiles overlap many
times over at a 20 m spacing, so that work is repeated many times (see benchmarks/bench_cut.py).

Outputs are built in a staging directory unique to the run, beside the target, under the target's
lock, and renamed into place at the end (geotiles.outputs), so an interrupted run never leaves a
directory that looks finished and two runs to one target never share a staging folder.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np
from PIL import Image
from pyproj import Transformer
import rasterio
from rasterio.enums import Resampling
from rasterio.transform import Affine
from rasterio.transform import from_origin
from rasterio.warp import reproject, transform_bounds
from rasterio.windows import Window, from_bounds
from shapely.geometry import Polygon
from tqdm import tqdm

from . import __version__
from .errors import InputError
from .grid import LocationGrid, grid_over, region_crs, to_ground
from .limits import MAX_PLANNED_TILES, MAX_SCALES, MAX_TILE_PX
from .index import INDEX_FILE, make_locations, make_tiles, write_index
from .outputs import check_destination, free_disk_bytes, staged_folder
from .raster import RasterSource, open_source, valid_pixel_bounds

# Disk estimate per tile pixel and per index row (JPEG at q95 of aerial imagery is ~0.3 B/px).
BYTES_PER_PIXEL = {"jpg": 0.5, "png": 3.0}
INDEX_BYTES_PER_TILE = 1024
# Target decoded-buffer side (in tile-resolution pixels) that sets how many locations a chunk has.
CHUNK_BUFFER_PX = 2048
# GDAL's block cache per process: large enough to serve the scales of one chunk from one decode.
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
        """Square blocks of flat location indices, each read as one window per input and scale."""
        extent_px = CHUNK_BUFFER_PX * self.options.size / self.options.tile_px
        side = max(1, int((extent_px - self.options.footprint_m(self.options.scales - 1)) // self.grid.spacing) + 1)
        blocks = []
        for r0 in range(0, self.grid.rows, side):
            for c0 in range(0, self.grid.cols, side):
                rows = np.arange(r0, min(r0 + side, self.grid.rows))
                cols = np.arange(c0, min(c0 + side, self.grid.cols))
                blocks.append((rows[:, None] * self.grid.cols + cols[None, :]).ravel())
        return blocks


def _ground_resolution(source: RasterSource, ground) -> float:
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
    plans = tuple(SourcePlan(s, _ground_resolution(s, ground)) for s in sources)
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


def _read_buffer(dataset, source: RasterSource, window: Window, factor: int):
    """The window decimated by ``factor``: colour bands plus a 0/255 validity band, uint8."""
    shape = (max(1, math.ceil(window.height / factor)), max(1, math.ceil(window.width / factor)))
    data = dataset.read(
        list(source.bands), window=window, out_shape=(len(source.bands), *shape),
        resampling=Resampling.average if factor > 1 else Resampling.nearest,
    )
    valid = dataset.dataset_mask(window=window, out_shape=shape, resampling=Resampling.nearest)
    stack = np.concatenate([source.scaling.apply(data), np.where(valid > 0, 255, 0).astype(np.uint8)[None]])
    transform = dataset.window_transform(window) @ Affine.scale(
        window.width / shape[1], window.height / shape[0]
    )
    return stack, transform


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
    """One north-up ground square centred on (x, y) warped by GDAL: exact for any CRS, slower."""
    out = np.zeros((stack.shape[0], tile_px, tile_px), dtype=stack.dtype)
    gsd = footprint / tile_px
    reproject(
        source=stack, destination=out, src_transform=src_transform, src_crs=src_crs,
        dst_transform=from_origin(x - footprint / 2, y + footprint / 2, gsd, gsd),
        dst_crs=ground_crs, resampling=Resampling.bilinear, src_nodata=None, dst_nodata=None,
    )
    return out


def _band_images(stack: np.ndarray) -> list[Image.Image]:
    """One float image per band: PIL's 8-bit bilinear truncates, its float one does not."""
    return [Image.fromarray(band.astype(np.float32)) for band in stack]


def render_tile(bands: list[Image.Image], coeffs, tile_px: int) -> np.ndarray:
    """Bilinear affine resampling of every band; rounded once, to uint8."""
    out = np.stack([
        np.asarray(band.transform((tile_px, tile_px), Image.AFFINE, tuple(coeffs), Image.BILINEAR))
        for band in bands
    ])
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def save_image(pixels: np.ndarray, path: Path, image_format: str, quality: int) -> None:
    """Bands-first array to an image file; deterministic bytes for the same pixels."""
    image = Image.fromarray(pixels[0] if pixels.shape[0] == 1 else np.moveaxis(pixels, 0, -1))
    path.parent.mkdir(parents=True, exist_ok=True)
    if image_format == "jpg":
        image.save(path, "JPEG", quality=quality)
    else:
        image.save(path, "PNG")


# Largest deviation (in buffer pixels) of the true map from its affine fit that is rendered by
# PIL's affine resampler; beyond it a tile goes through GDAL's exact warper.
AFFINE_TOLERANCE_PX = 0.05


def cut_chunk(plan: Plan, flat: np.ndarray, staging: Path) -> list[tuple[int, int, int, float]]:
    """Cut every tile of one chunk; returns (location, source, scale, nodata_fraction) kept."""
    options, grid = plan.options, plan.grid
    xs, ys = grid.xy(flat)
    ids = grid.location_ids(flat)
    n = options.tile_px
    kept = []
    for source_index, source_plan in enumerate(plan.sources):
        source = source_plan.source
        with source.open() as dataset:
            full = Window(0, 0, dataset.width, dataset.height)
            for scale in range(options.scales):
                footprint = options.footprint_m(scale)
                half = footprint / 2 + 2 * source_plan.ground_res_m
                bounds = transform_bounds(
                    grid.crs, dataset.crs, xs.min() - half, ys.min() - half,
                    xs.max() + half, ys.max() + half, densify_pts=21,
                )
                window = _pixel_window(from_bounds(*bounds, transform=dataset.transform), full)
                if window is None:
                    continue
                factor = max(1, int(footprint / n / source_plan.ground_res_m))
                stack, transform = _read_buffer(dataset, source, window, factor)
                bands = _band_images(stack)
                coeffs, residual = tile_affines(grid.crs, dataset.crs, transform, xs, ys, footprint, n)
                for k in range(len(flat)):
                    if residual[k] <= AFFINE_TOLERANCE_PX:
                        tile = render_tile(bands, coeffs[k], n)
                    else:
                        tile = warp_tile(stack, transform, dataset.crs, grid.crs, xs[k], ys[k], footprint, n)
                    mask, pixels = tile[-1], tile[:-1]
                    invalid = 1.0 - float(mask.mean()) / 255.0
                    if invalid > options.max_nodata + 1e-6:
                        continue
                    if invalid > 1e-6:
                        pixels = np.where(mask >= 128, pixels, 0).astype(np.uint8)
                    relative = tile_path(source.epoch, scale, ids[k], options.image_format)
                    save_image(pixels, staging / relative, options.image_format, options.quality)
                    kept.append((int(flat[k]), source_index, scale, round(invalid, 6)))
    return kept


def _run_chunk(args):
    plan, flat, staging = args
    with rasterio.Env(GDAL_CACHEMAX=GDAL_CACHE_BYTES):  # worker processes start with GDAL's default
        return len(flat), cut_chunk(plan, flat, staging)


def cut(rasters, out, options: CutOptions = CutOptions(), *, workers: int = 1,
        overwrite: bool = False, force: bool = False, progress: bool = False) -> Path:
    """Cut ``rasters`` (epochs of one area) into tiles under ``out`` with ``out/index.gpkg``.

    ``force`` lets a plan past :data:`MAX_PLANNED_TILES` or the estimated free disk go ahead.
    """
    out = Path(out)
    with rasterio.Env(GDAL_CACHEMAX=GDAL_CACHE_BYTES):
        return _cut(list(rasters), out, options, workers, overwrite, force, progress)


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
         progress: bool) -> Path:
    check_destination(out, rasters, overwrite=overwrite)  # before minutes of planning
    plan = plan_cut(rasters, options)
    check_plan(plan, out, force=force)
    with staged_folder(out, "geotiles cut", rasters, overwrite=overwrite) as staging:
        kept = _execute(plan, staging, workers, progress)
        if not kept:
            raise InputError(
                plan.sources[0].source.path if len(plan.sources) == 1 else out,
                f"no tile has at most {options.max_nodata:g} of nodata; nothing to index",
            )
        _write_cut_index(plan, kept, staging)
    return Path(os.path.abspath(out)) / INDEX_FILE


def _execute(plan: Plan, staging: Path, workers: int, progress: bool):
    chunks = plan.chunks()
    tasks = [(plan, flat, staging) for flat in chunks]
    kept: list[tuple[int, int, int, float]] = []
    bar = tqdm(total=plan.grid.size, unit="loc", desc="cut", disable=not progress)
    with bar:
        if workers == 1:
            results = map(_run_chunk, tasks)
            for done, rows in results:
                kept.extend(rows)
                bar.update(done)
        else:
            context = get_context("spawn")
            with ProcessPoolExecutor(workers, mp_context=context) as pool:
                for done, rows in pool.map(_run_chunk, tasks):
                    kept.extend(rows)
                    bar.update(done)
    kept.sort()
    return kept


def _write_cut_index(plan: Plan, kept, staging: Path) -> None:
    options, grid = plan.options, plan.grid
    flat = np.array([k[0] for k in kept])
    source_index = np.array([k[1] for k in kept])
    scale = np.array([k[2] for k in kept])
    x, y = grid.xy(flat)
    ids = grid.location_ids(flat)
    lon, lat = grid.lonlat(x, y)
    half = np.array([options.footprint_m(s) / 2 for s in scale])
    corner_x = np.stack([x - half, x + half, x + half, x - half], axis=1)
    corner_y = np.stack([y + half, y + half, y - half, y - half], axis=1)
    corner_lon, corner_lat = grid.lonlat(corner_x, corner_y)
    epochs = [plan.sources[i].source.epoch for i in source_index]
    records = [
        {
            "tile_id": f"{ids[i]}_s{scale[i]}_{epochs[i]}",
            "location_id": ids[i],
            "platform": "satellite",
            "scale": int(scale[i]),
            "epoch": epochs[i],
            "gsd_m": 2 * half[i] / options.tile_px,
            "lon": lon[i],
            "lat": lat[i],
            "nodata_fraction": kept[i][3],
            "location": tile_path(epochs[i], int(scale[i]), ids[i], options.image_format),
        }
        for i in range(len(kept))
    ]
    footprints = [Polygon(zip(corner_lon[i], corner_lat[i])) for i in range(len(kept))]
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
    write_index(staging, locations, make_tiles(records, footprints), meta)
