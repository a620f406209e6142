"""The "satellite version" of an orthophoto: coarser, in another CRS, differently processed.

The mirror of :mod:`geotiles.simulate`: where simulate makes a drone's view of a map, degrade
makes a satellite product of a drone mosaic, so that one orthophoto gives both platforms of a
cross-platform benchmark. What changes, and why each is realistic (:class:`DegradeSettings`):

- resolution and grid: area-averaged to ``gsd_m`` ground metres per pixel in another CRS
  (by default the UTM zone of the centre), so the two platforms share no pixel grid;
- optics and atmosphere: a Gaussian blur, then a flat, lifted tone curve (haze);
- processing: less saturation, a cooler white balance, a gamma;
- sensor and product: Gaussian noise and a JPEG round trip;
- co-registration: the georeferencing shifted by ``shift_m`` (east, north) ground metres.

The output is written block by block (``block_px`` a side, plus a margin that covers the blur
and whole JPEG blocks), so memory stays bounded whatever the raster's size. Each block is the
whole-raster result cut out, up to float rounding (tests/test_degrade.py): the margin holds
every pixel the blur and JPEG reach, JPEG blocks align with the raster's own 16-pixel grid, and
the noise is a function of the pixel's position and the seed, not of the block order. GDAL's
averaging of a block and of the whole raster differ by about 0.002 of a level, which flips the
8-bit rounding of a few pixels in ten thousand; the JPEG round trip spreads such a flip over its
16-pixel block, so another ``block_px`` changes a few per cent of the pixels by a few levels
(same settings, same bytes). Input is read through
:mod:`geotiles.raster` (masks, alpha, nodata, ``--nodata``, 16-bit scaling); empty areas stay
empty: written as 0 under a nodata tag of 0, valid pixels kept at 1 or more.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rasterio
from pyproj import CRS, Transformer
from pyproj.exceptions import CRSError
from rasterio.io import DatasetReader
from rasterio.transform import Affine
from rasterio.warp import Resampling, calculate_default_transform, reproject, transform_bounds
from rasterio.windows import Window, from_bounds
from tqdm import tqdm

from .errors import InputError
from .failures import out_of_room
from .geodesy import local_crs
from .image_effects import decode_jpeg, encode_jpeg, masked_blur, scale_saturation, to_uint8, tone_curve, white_balance
from .limits import MAX_GROUND_M, MAX_SEED
from .outputs import atomic_file, check_destination, locked
from .raster import RasterSource, all_valid, open_source, quiet_libtiff
from .settings import check_settings, setting

# Past this many pixels a side the GSD is a typo (1 mm over a city), not a plan; below this
# many the output is not an image of the orthophoto but a few averaged pixels.
MAX_OUTPUT_SIDE_PX = 200_000
MIN_OUTPUT_SIDE_PX = 8
MAX_GSD_M = 1_000.0  # coarser than MODIS' 250 m: not an image of a UAV's orthophoto
MAX_BLUR_PX = 50.0  # the blur's margin (4 sigma) is read around every block
MAX_GAIN = 10.0  # of saturation, white balance and gamma: past it every pixel clips
# JPEG codes 16 x 16 pixel blocks (4:2:0 chroma): blocks and margins are multiples of it, so a
# block's JPEG round trip codes the same pixel groups as one of the whole raster would.
JPEG_BLOCK_PX = 16
# The noise is drawn per cell of this fixed grid, each from its own seeded generator.
NOISE_CELL_PX = 256
# Below this many source pixels per output pixel the warper averages the source directly;
# above, GDAL first reads the source decimated (average) to at most this factor.
MAX_SOURCE_PER_OUTPUT_PX = 2
# A read marker for "no valid source pixel": scaled samples are 0..255.
_EMPTY = -1.0


@dataclass(frozen=True)
class DegradeSettings:
    """How the satellite version differs from the orthophoto. The defaults are the look the
    benchmarks' cross-platform regions were built with (benchmarks/regions.py), without a shift:

    - ``gsd_m`` 0.5: ground metres per pixel (Pleiades Neo / WorldView class), converted to the
      CRS's units at the raster's centre (in UTM within 0.04 % of the CRS metre).
    - ``crs`` "utm": the UTM zone of the centre; or any CRS pyproj knows ("EPSG:3857").
    - ``blur_sigma_px`` 0.8: optics and atmosphere, in output pixels.
    - ``saturation`` 0.75, ``white_balance`` (0.94, 0.98, 1.06): a flatter, cooler product.
    - ``gamma`` 1.15, ``black_level`` 0.08, ``white_level`` 0.93: darker mid-tones, lifted blacks
      and lowered whites (haze, a scene-wide stretch).
    - ``noise_sigma`` 3.0: Gaussian sensor noise on the 0..255 scale.
    - ``jpeg_quality`` 50: a JPEG round trip (None: none), an archive product's artefacts.
    - ``shift_m`` (0, 0): (east, north) ground metres the image is moved by against its true
      place, a co-registration error; (1.2, -0.8) in the benchmarks.
    - ``seed`` 0: the noise; the same seed gives the same bytes.
    - ``block_px`` 256: output pixels a side processed at once (memory; the result only within
      float rounding, see above).
    """

    gsd_m: float = setting(0.5, "Ground metres per output pixel (converted to the CRS's units "
                                "at the centre).", unit="m", low=0, low_open=True,
                           high=MAX_GSD_M, flag="--gsd")
    crs: str = setting("utm", "Output CRS: 'utm' (the zone of the centre) or any CRS PROJ knows, "
                              "e.g. EPSG:3857.")
    blur_sigma_px: float = setting(0.8, "Gaussian blur sigma (optics, atmosphere); 0: none.",
                                   unit="px", low=0, high=MAX_BLUR_PX, flag="--blur")
    saturation: float = setting(0.75, "Colour saturation factor (1: unchanged, 0: grey).", low=0,
                                high=MAX_GAIN)
    white_balance: tuple[float, float, float] = setting(
        (0.94, 0.98, 1.06), "Gains R,G,B (this default: cooler).", low=0, low_open=True,
        high=MAX_GAIN, count=3)
    gamma: float = setting(1.15, "Tone-curve exponent (> 1 darkens the mid-tones).",
                           low=1 / MAX_GAIN, high=MAX_GAIN)
    black_level: float = setting(0.08, "Output black level (lifted blacks: haze).", low=0, high=1,
                                 option=False)
    white_level: float = setting(0.93, "Output white level (lowered whites: haze).", low=0,
                                 high=1, option=False)
    noise_sigma: float = setting(3.0, "Gaussian noise sigma on the 0..255 scale; 0: none.", low=0,
                                 high=255, flag="--noise")
    jpeg_quality: int | None = setting(50, "Quality of a JPEG round trip of the pixels (None: "
                                           "none).", low=1, high=100, option=False)
    shift_m: tuple[float, float] = setting(
        (0.0, 0.0), "EAST,NORTH ground metres the image is moved by against its true place (a "
        "co-registration error; each at most the raster's own extent).", unit="m",
        low=-MAX_GROUND_M, high=MAX_GROUND_M, count=2, flag="--shift")
    seed: int = setting(0, "Seed of the noise: the same seed gives the same bytes.", low=0,
                        high=MAX_SEED)
    block_px: int = setting(256, "Output pixels a side processed at once.", unit="px",
                            low=JPEG_BLOCK_PX, option=False)

    def __post_init__(self) -> None:
        check_settings(self)
        if not self.black_level < self.white_level:
            raise InputError(None, f"black_level must be below white_level, not {self.black_level:g} "
                                   f"and {self.white_level:g}")
        if self.block_px % JPEG_BLOCK_PX:
            raise InputError(None, f"block_px must be a multiple of {JPEG_BLOCK_PX}, not {self.block_px}")
        target_crs(self.crs, 0.0, 0.0)  # fail now on a CRS pyproj does not know

    def margin_px(self) -> int:
        """Pixels read around a block so that its own pixels come out as in the whole raster:
        the blur's reach (scipy truncates at 4 sigma) in whole JPEG blocks, and one JPEG block
        more, because a decoder's chroma upsampling reads into the neighbouring block, whose
        pixels must themselves be out of the blur's reach of the margin's edge."""
        reach = int(4.0 * self.blur_sigma_px + 0.5)
        whole_blocks = JPEG_BLOCK_PX * math.ceil(reach / JPEG_BLOCK_PX)
        return whole_blocks + (JPEG_BLOCK_PX if self.jpeg_quality is not None else 0)


@dataclass(frozen=True)
class OutputGrid:
    crs: CRS
    transform: Affine  # where the pixels were sampled (the true place)
    width: int
    height: int
    shift: tuple[float, float]  # (x, y) CRS units added to the written georeferencing

    def written_transform(self) -> Affine:
        return Affine.translation(*self.shift) @ self.transform


@dataclass(frozen=True)
class DegradeReport:
    path: Path
    crs: str
    width: int
    height: int
    valid_fraction: float


def target_crs(name: str, lon: float, lat: float) -> CRS:
    """``name`` as a CRS; "utm" is the UTM zone (WGS84) of (lon, lat)."""
    if name.lower() == "utm":
        zone = min(60, int((lon + 180) // 6) + 1)
        return CRS.from_epsg((32700 if lat < 0 else 32600) + zone)
    try:
        return CRS.from_user_input(name)
    except CRSError as exc:
        raise InputError(None, f"crs {name!r} is not a CRS that PROJ knows ({exc})") from None


def crs_units_per_metre(crs: CRS, lon: float, lat: float) -> tuple[float, float]:
    """CRS units per ground metre east and north at (lon, lat): 1 / cos(lat) in EPSG:3857."""
    to_crs = Transformer.from_crs(local_crs(lon, lat), crs, always_xy=True)
    xs, ys = to_crs.transform([-0.5, 0.5, 0.0, 0.0], [0.0, 0.0, -0.5, 0.5])
    return math.hypot(xs[1] - xs[0], ys[1] - ys[0]), math.hypot(xs[3] - xs[2], ys[3] - ys[2])


def shift_in_crs(crs: CRS, lon: float, lat: float, shift_m: tuple[float, float]) -> tuple[float, float]:
    """The (east, north) ground-metre offset at (lon, lat) as an (x, y) offset in CRS units."""
    to_crs = Transformer.from_crs(local_crs(lon, lat), crs, always_xy=True)
    xs, ys = to_crs.transform([0.0, shift_m[0]], [0.0, shift_m[1]])
    return xs[1] - xs[0], ys[1] - ys[0]


def output_grid(dataset: DatasetReader, settings: DegradeSettings) -> OutputGrid:
    """The pixel grid of the satellite version: it covers the orthophoto's bounds."""
    west, south, east, north = transform_bounds(dataset.crs, "EPSG:4326", *dataset.bounds)
    lon, lat = (west + east) / 2, (south + north) / 2
    crs = target_crs(settings.crs, lon, lat)
    per_east, per_north = crs_units_per_metre(crs, lon, lat)
    transform, width, height = calculate_default_transform(
        dataset.crs, crs, dataset.width, dataset.height, *dataset.bounds,
        resolution=(settings.gsd_m * per_east, settings.gsd_m * per_north))
    return OutputGrid(crs, transform, width, height, shift_in_crs(crs, lon, lat, settings.shift_m))


def check_grid(grid: OutputGrid, settings: DegradeSettings, ortho: str | os.PathLike) -> None:
    """Refuse, once the raster is open, an output that is not an image of it (too many or too
    few pixels a side for the GSD) or a shift that moves it beyond its own extent."""
    size = f"makes a {grid.width} x {grid.height} px output"
    if max(grid.width, grid.height) > MAX_OUTPUT_SIDE_PX:
        raise InputError(ortho, f"a GSD of {settings.gsd_m:g} m {size}, past "
                                f"{MAX_OUTPUT_SIDE_PX:,} a side")
    if min(grid.width, grid.height) < MIN_OUTPUT_SIDE_PX:
        raise InputError(ortho, f"a GSD of {settings.gsd_m:g} m {size}, below "
                                f"{MIN_OUTPUT_SIDE_PX} a side: lower {{gsd_m}}",
                         arguments={"gsd_m": "gsd_m"})
    extent = (grid.width * settings.gsd_m, grid.height * settings.gsd_m)  # ground metres
    if any(abs(shift) > side for shift, side in zip(settings.shift_m, extent)):
        east, north = settings.shift_m
        raise InputError(ortho, f"a shift of {east:g},{north:g} m ({{shift_m}}) moves the image "
                                f"beyond its own {extent[0]:,.0f} x {extent[1]:,.0f} m extent; a "
                                "co-registration error is at most that",
                         arguments={"shift_m": "shift_m"})


def noise_field(seed: int, row0: int, col0: int, shape: tuple[int, int], sigma: float) -> np.ndarray:
    """Gaussian noise (rows, cols, 3) for the output pixels from (row0, col0) on: each cell of a
    fixed grid has its own generator seeded by (seed, cell), so a pixel's noise does not depend
    on the block it was processed in."""
    rows, cols = shape
    out = np.empty((rows, cols, 3), np.float32)
    for cell_row in range(row0 // NOISE_CELL_PX, (row0 + rows - 1) // NOISE_CELL_PX + 1):
        for cell_col in range(col0 // NOISE_CELL_PX, (col0 + cols - 1) // NOISE_CELL_PX + 1):
            rng = np.random.default_rng([seed, cell_row, cell_col])
            cell = rng.normal(0.0, sigma, (NOISE_CELL_PX, NOISE_CELL_PX, 3)).astype(np.float32)
            top, left = cell_row * NOISE_CELL_PX, cell_col * NOISE_CELL_PX
            r0, r1 = max(row0, top), min(row0 + rows, top + NOISE_CELL_PX)
            c0, c1 = max(col0, left), min(col0 + cols, left + NOISE_CELL_PX)
            out[r0 - row0:r1 - row0, c0 - col0:c1 - col0] = cell[r0 - top:r1 - top, c0 - left:c1 - left]
    return out


def degrade_pixels(rgb: np.ndarray, valid: np.ndarray, settings: DegradeSettings,
                   origin: tuple[int, int] = (0, 0)) -> np.ndarray:
    """The effects on resampled pixels: float RGB (rows, cols, 3) in 0..255 and their validity,
    at output pixel ``origin`` (row, col), to uint8 with 0 exactly where ``valid`` is False.

    ``origin`` places the noise; for the JPEG round trip to match the whole raster's it must be
    a multiple of 16 (as the blocks of :func:`degrade` are)."""
    image = masked_blur(rgb / np.float32(255.0), settings.blur_sigma_px, valid)
    image = white_balance(scale_saturation(image, settings.saturation), settings.white_balance)
    image = tone_curve(image, settings.gamma, settings.black_level, settings.white_level) * 255.0
    if settings.noise_sigma > 0:
        image = image + noise_field(settings.seed, *origin, valid.shape, settings.noise_sigma)
    pixels = to_uint8(image / np.float32(255.0))
    if settings.jpeg_quality is not None:
        pixels = decode_jpeg(encode_jpeg(pixels, settings.jpeg_quality))
    pixels = np.maximum(pixels, 1)  # 0 is the nodata value
    pixels[~valid] = 0
    return pixels


def resample_block(dataset: DatasetReader, source: RasterSource, grid: OutputGrid, window: Window,
                   factor: int) -> tuple[np.ndarray, np.ndarray]:
    """The orthophoto averaged onto the output pixels of ``window``: float RGB (rows, cols, 3)
    in 0..255 and the validity (more than half of the pixel's ground valid in the source)."""
    rows, cols = int(window.height), int(window.width)
    rgb = np.full((3, rows, cols), _EMPTY, np.float32)
    coverage = np.zeros((rows, cols), np.float32)
    dst_transform = grid.transform @ Affine.translation(window.col_off, window.row_off)
    left, top = dst_transform @ (0, 0)
    right, bottom = dst_transform @ (cols, rows)
    bounds = transform_bounds(grid.crs, dataset.crs, min(left, right), min(top, bottom),
                              max(left, right), max(top, bottom), densify_pts=21)
    # A few source pixels more than the footprint: averaging needs every pixel under the edge.
    read = from_bounds(*bounds, transform=dataset.transform)
    pad = 2 * factor
    col0 = max(0, math.floor(read.col_off) - pad)
    row0 = max(0, math.floor(read.row_off) - pad)
    col1 = min(dataset.width, math.ceil(read.col_off + read.width) + pad)
    row1 = min(dataset.height, math.ceil(read.row_off + read.height) + pad)
    if col1 <= col0 or row1 <= row0:
        return np.moveaxis(rgb, 0, -1), coverage > 0.5
    read = Window(col0, row0, col1 - col0, row1 - row0)
    shape = (math.ceil(read.height / factor), math.ceil(read.width / factor))
    samples = dataset.read(list(source.bands), window=read, out_shape=(len(source.bands), *shape),
                           resampling=Resampling.average if factor > 1 else Resampling.nearest)
    samples = source.scaling.apply(samples).astype(np.float32)
    if samples.shape[0] == 1:
        samples = np.repeat(samples, 3, axis=0)
    if all_valid(dataset):
        valid = np.ones(shape, np.float32)
    else:  # averaged mask: a read pixel with any invalid source pixel under it is invalid
        valid = (dataset.dataset_mask(window=read, out_shape=shape, resampling=Resampling.average)
                 == 255).astype(np.float32)
    samples[:, valid == 0] = _EMPTY
    src_transform = dataset.window_transform(read) @ Affine.scale(read.width / shape[1],
                                                                  read.height / shape[0])
    warp = dict(src_transform=src_transform, src_crs=dataset.crs, dst_transform=dst_transform,
                dst_crs=grid.crs, resampling=Resampling.average)
    reproject(samples, rgb, src_nodata=_EMPTY, dst_nodata=_EMPTY, **warp)
    reproject(valid, coverage, dst_nodata=0.0, **warp)
    return np.moveaxis(rgb, 0, -1), coverage > 0.5


def blocks(grid: OutputGrid, settings: DegradeSettings) -> Iterator[tuple[Window, Window]]:
    """(core window, window with margin) of each block, row by row; both start on the JPEG grid."""
    margin = settings.margin_px()
    size = settings.block_px
    for row in range(0, grid.height, size):
        for col in range(0, grid.width, size):
            core = Window(col, row, min(size, grid.width - col), min(size, grid.height - row))
            col0, row0 = max(0, col - margin), max(0, row - margin)
            col1 = min(grid.width, col + size + margin)
            row1 = min(grid.height, row + size + margin)
            yield core, Window(col0, row0, col1 - col0, row1 - row0)


def degrade(ortho: str | os.PathLike, out: str | os.PathLike,
            settings: DegradeSettings = DegradeSettings(), *, nodata: float | None = None,
            overwrite: bool = False, progress: bool = False) -> DegradeReport:
    """Write the satellite version of ``ortho`` to ``out``: a tiled, deflate-compressed RGB
    GeoTIFF, nodata 0, made under a temporary name and renamed when whole."""
    source = open_source(ortho, nodata)
    out = check_destination(out, [ortho], overwrite=overwrite, folder=False)
    made = _missing_folders(out.parent)  # the lock file is the first thing made there
    try:
        with locked(out), source.open() as dataset:
            grid = output_grid(dataset, settings)
            check_grid(grid, settings, ortho)
            with atomic_file(out) as temporary:
                try:
                    valid_count = _write(dataset, source, grid, settings, temporary, progress)
                except Exception as exc:
                    # GDAL's write error ("write error at scanline 0") names no cause: find it
                    # while the file is there.
                    cause = None if isinstance(exc, InputError) else out_of_room(temporary, out)
                    if cause is None:
                        raise
                    raise cause from exc
    except BaseException:
        for folder in made:  # only the folders this run made, once empty again
            if folder.is_dir() and not any(folder.iterdir()):
                folder.rmdir()
        raise
    return DegradeReport(out, grid.crs.to_string(), grid.width, grid.height,
                         valid_count / (grid.width * grid.height))


def _write(dataset, source: RasterSource, grid: OutputGrid, settings: DegradeSettings,
           path: Path, progress: bool) -> int:
    """Write the satellite version block by block to ``path``; the number of valid pixels."""
    factor = max(1, int(min(dataset.width / grid.width, dataset.height / grid.height)
                        // MAX_SOURCE_PER_OUTPUT_PX))
    profile = dict(driver="GTiff", width=grid.width, height=grid.height, count=3, dtype="uint8",
                   crs=grid.crs, transform=grid.written_transform(), nodata=0, tiled=True,
                   blockxsize=256, blockysize=256, compress="deflate", predictor=2,
                   photometric="RGB", interleave="pixel")
    count = math.ceil(grid.width / settings.block_px) * math.ceil(grid.height / settings.block_px)
    valid_count = 0
    quiet_libtiff()  # its "_tiffWriteProc: File too large." would be a second line
    with rasterio.open(path, "w", **profile) as dst:
        for core, outer in tqdm(blocks(grid, settings), total=count, unit="block",
                                disable=not progress):
            rgb, valid = resample_block(dataset, source, grid, outer, factor)
            pixels = degrade_pixels(rgb, valid, settings, (int(outer.row_off), int(outer.col_off)))
            row0, col0 = int(core.row_off - outer.row_off), int(core.col_off - outer.col_off)
            inner = (slice(row0, row0 + int(core.height)), slice(col0, col0 + int(core.width)))
            dst.write(np.moveaxis(pixels[inner], -1, 0), window=core)
            valid_count += int(valid[inner].sum())
    return valid_count


def _missing_folders(folder: Path) -> list[Path]:
    """``folder`` and its ancestors that do not exist yet, deepest first."""
    missing = []
    while not folder.exists():
        missing.append(folder)
        folder = folder.parent
    return missing
