"""Simulated UAV views: what a camera over each location of a dataset would see of an orthophoto.

The orthophoto may differ from the satellite rasters in source, date and resolution; that
difference is the cross-platform, cross-time gap the retrieval model must bridge.

Each view is one homography from image pixels to orthophoto pixels, composed of
- the camera (:mod:`geotiles.camera`): image pixel -> ground metres in a local azimuthal
  equidistant frame centred on the location (ellipsoidal distances from the centre are exact
  there, so the footprint is in true ground metres whatever the orthophoto's CRS), and
- ground metres -> orthophoto pixel: the pyproj transform into the orthophoto's CRS followed by
  its geotransform, replaced by a least-squares affine fit over the views' footprints. Within
  100 m of the centre that fit is off by about 0.02 mm in UTM, 0.5 mm in EPSG:4326 at 28 deg and
  3 mm (EPSG:3857 units) at 60 deg N, where Mercator's scale changes fastest; it is checked at
  run time against ``MAX_AFFINE_ERROR_PX``.
The orthophoto is read once per location (and decimation), only over the window of its views'
footprints and decimated by GDAL (average) when it is much finer than the views, then sampled
bilinearly at every view pixel.

Randomness (heading, tilt, jitter, appearance) comes from a generator seeded by (seed,
location_id, altitude, view number), so a view is the same whatever the order, subset or
number of workers it was made with.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import shutil
import tempfile
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from functools import lru_cache, partial
from pathlib import Path

import numpy as np
import pandas as pd
from pyproj import CRS, Proj, Transformer
from rasterio.enums import Resampling
from rasterio.windows import Window
from scipy import ndimage
from shapely.geometry import Polygon
from tqdm import tqdm

from .appearance import Appearance, AppearanceRanges, apply_appearance, draw_appearance, encode_jpeg
from .camera import (
    DEFAULT_HFOV_DEG,
    MIN_DEPRESSION_DEG,
    Camera,
    Pose,
    apply_homography,
    gsd_at_centre,
    homography_jacobian,
    image_to_ground,
)
from .errors import InputError
from .geodesy import local_crs
from .index import index_path, make_tiles, read_index, update_index
from .limits import MAX_ALTITUDE_M, MAX_PLANNED_TILES, MAX_VIEW_PX, MAX_VIEWS_PER_ALTITUDE
from .outputs import OutputExists, free_disk_bytes, holds_lock, publish
from .raster import RasterSource, open_source

DEFAULT_SIZE = (512, 384)
JPEG_BYTES_PER_PIXEL = 0.5  # disk estimate of a view saved as JPEG at q95
# The local affine replacing the CRS transform must stay this close to the exact transform:
# a quarter pixel is below what bilinear sampling resolves.
MAX_AFFINE_ERROR_PX = 0.25
# Extra orthophoto pixels read around the footprint so bilinear sampling never runs off the read.
READ_MARGIN_PX = 2
UAV_DIR = "uav"


@dataclass(frozen=True)
class SimulateConfig:
    """How views are drawn. ``heading_deg=None`` draws a heading per view, uniform in [0, 360).

    Tilt is uniform in [0, max_tilt_deg] towards a uniform bearing (gimbals hold nadir to a
    few degrees); the jitter offset is uniform over a disc of radius ``jitter_m``.
    """

    altitudes_m: tuple[float, ...] = (80.0, 90.0, 100.0)
    views_per_altitude: int = 1
    width_px: int = DEFAULT_SIZE[0]
    height_px: int = DEFAULT_SIZE[1]
    hfov_deg: float = DEFAULT_HFOV_DEG
    heading_deg: float | None = None
    max_tilt_deg: float = 3.0
    jitter_m: float = 0.0
    max_invalid_fraction: float = 0.01
    seed: int = 0
    appearance: AppearanceRanges = field(default_factory=AppearanceRanges)

    def __post_init__(self):
        numbers = (*self.altitudes_m, self.hfov_deg, self.max_tilt_deg, self.jitter_m,
                   self.max_invalid_fraction, 0.0 if self.heading_deg is None else self.heading_deg)
        if not all(math.isfinite(v) for v in numbers):
            raise ValueError("altitudes, field of view, heading, tilt, jitter and max invalid "
                             "share must be finite numbers")
        if not self.altitudes_m or min(self.altitudes_m) <= 0 or max(self.altitudes_m) > MAX_ALTITUDE_M:
            raise ValueError(f"altitudes must be positive and at most {MAX_ALTITUDE_M:g} m, "
                             f"got {self.altitudes_m}")
        if not 1 <= self.views_per_altitude <= MAX_VIEWS_PER_ALTITUDE:
            raise ValueError(f"views per altitude must be 1 to {MAX_VIEWS_PER_ALTITUDE}, "
                             f"got {self.views_per_altitude}")
        if not (8 <= self.width_px <= MAX_VIEW_PX and 8 <= self.height_px <= MAX_VIEW_PX):
            raise ValueError(f"a view is 8 to {MAX_VIEW_PX} pixels a side, got "
                             f"{self.width_px}x{self.height_px}")
        if self.max_tilt_deg < 0 or self.jitter_m < 0:
            raise ValueError("tilt and jitter must be >= 0")
        if not 0.0 <= self.max_invalid_fraction < 1.0:
            raise ValueError(f"max invalid fraction must be in [0, 1), got {self.max_invalid_fraction}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        camera = self.camera()
        half_diagonal = math.degrees(
            math.atan(math.hypot(camera.width_px, camera.height_px) / 2 / camera.focal_px)
        )
        if half_diagonal + self.max_tilt_deg > 90.0 - MIN_DEPRESSION_DEG:
            raise ValueError(
                f"a {self.hfov_deg} deg field of view tilted by {self.max_tilt_deg} deg "
                "would see the horizon"
            )

    def camera(self) -> Camera:
        return Camera(self.width_px, self.height_px, self.hfov_deg)


@dataclass(frozen=True)
class ViewPlan:
    pose: Pose
    appearance: Appearance


@dataclass
class SimulateReport:
    views_written: int
    views_skipped: int
    locations_covered: int
    locations_uncovered: int
    output_dir: Path


def view_rng(seed: int, location_id: str, altitude_m: float, k: int) -> np.random.Generator:
    """A generator that depends only on the view's identity (hash() is salted per process)."""
    location_key = int.from_bytes(hashlib.sha256(location_id.encode()).digest()[:8], "little")
    return np.random.default_rng([seed, location_key, round(altitude_m * 1000), k])


def plan_view(config: SimulateConfig, location_id: str, altitude_m: float, k: int) -> ViewPlan:
    rng = view_rng(config.seed, location_id, altitude_m, k)
    # Always draw every number, in one order, so a fixed heading leaves the rest unchanged.
    heading = rng.uniform(0.0, 360.0)
    tilt = rng.uniform(0.0, config.max_tilt_deg)
    tilt_azimuth = rng.uniform(0.0, 360.0)
    jitter_radius = config.jitter_m * math.sqrt(rng.uniform())
    jitter_bearing = math.radians(rng.uniform(0.0, 360.0))
    pose = Pose(
        altitude_m=altitude_m,
        heading_deg=float(heading if config.heading_deg is None else config.heading_deg % 360.0),
        tilt_deg=float(tilt),
        tilt_azimuth_deg=float(tilt_azimuth),
        east_m=jitter_radius * math.sin(jitter_bearing),
        north_m=jitter_radius * math.cos(jitter_bearing),
    )
    return ViewPlan(pose, draw_appearance(rng, config.appearance))


def local_frame(lon: float, lat: float) -> Proj:
    """The ground metres around the location (:func:`geotiles.geodesy.local_crs`) as a Proj,
    which maps (east, north) arrays to lon/lat with ``inverse=True``."""
    return Proj(local_crs(lon, lat))


@lru_cache(maxsize=8)
def _lonlat_to(crs_wkt: str) -> Transformer:
    """One transformer per orthophoto CRS and process: building one takes milliseconds."""
    return Transformer.from_crs("EPSG:4326", CRS.from_wkt(crs_wkt), always_xy=True)


def local_ground_to_pixel(
    frame: Proj, crs, transform, reach_m: float, samples: int = 5
) -> tuple[np.ndarray, float]:
    """Affine (3x3) from local ground metres to raster (col, row) over [-reach, reach]^2, and its
    largest error in pixels, measured between the fitting points where a fit is worst."""
    lonlat_to_crs = _lonlat_to(crs.to_wkt())
    inverse = ~transform

    def exact(east, north):
        x, y = lonlat_to_crs.transform(*frame(east, north, inverse=True))
        col, row = inverse @ (np.asarray(x), np.asarray(y))
        return np.column_stack([col, row])

    ticks = np.linspace(-reach_m, reach_m, samples)
    east, north = (a.ravel() for a in np.meshgrid(ticks, ticks))
    coefficients, *_ = np.linalg.lstsq(
        np.column_stack([east, north, np.ones_like(east)]), exact(east, north), rcond=None
    )
    matrix = np.vstack([coefficients.T, [0.0, 0.0, 1.0]])
    between = (ticks[:-1] + ticks[1:]) / 2
    east, north = (a.ravel() for a in np.meshgrid(between, between))
    error = np.abs(apply_homography(matrix, np.column_stack([east, north])) - exact(east, north))
    return matrix, float(error.max())


def decimation(image_to_raster: np.ndarray, camera: Camera) -> int:
    """Whole orthophoto pixels per view pixel where the view is finest: GDAL averages that many
    into one before bilinear sampling, so a fine orthophoto does not alias."""
    points = np.vstack([camera.corners_px(), [[camera.width_px / 2, camera.height_px / 2]]])
    stretch = min(
        np.linalg.svd(homography_jacobian(image_to_raster, p), compute_uv=False).min()
        for p in points
    )
    return max(1, math.floor(stretch))


@dataclass
class Patch:
    """A decimated read: (rows, cols, 4) float32 of RGB in [0, 1] and validity (0 or 1), placed
    by the raster (col, row) of its corner and its read pixels per raster pixel."""

    stack: np.ndarray
    origin: tuple[int, int]
    scale: tuple[float, float]


def read_patch(dataset, source: RasterSource, corners: np.ndarray, factor: int) -> Patch | None:
    """The bounding box of raster (col, row) ``corners``, clipped to the raster, decimated by
    ``factor``; None when it misses the raster."""
    margin = READ_MARGIN_PX * factor
    col0 = max(0, math.floor(corners[:, 0].min()) - margin)
    row0 = max(0, math.floor(corners[:, 1].min()) - margin)
    col1 = min(dataset.width, math.ceil(corners[:, 0].max()) + margin)
    row1 = min(dataset.height, math.ceil(corners[:, 1].max()) + margin)
    if col1 - col0 < 2 * factor or row1 - row0 < 2 * factor:
        return None
    window = Window(col0, row0, col1 - col0, row1 - row0)
    shape = (math.ceil(window.height / factor), math.ceil(window.width / factor))
    resampling = Resampling.average if factor > 1 else Resampling.nearest
    data = dataset.read(
        list(source.bands), window=window, out_shape=(len(source.bands), *shape),
        resampling=resampling,
    )
    # Averaged mask: any invalid orthophoto pixel under a read pixel makes it invalid.
    valid = dataset.dataset_mask(window=window, out_shape=shape, resampling=resampling) == 255
    rgb = source.scaling.apply(data)
    if rgb.shape[0] == 1:
        rgb = np.repeat(rgb, 3, axis=0)
    stack = np.empty((*shape, 4), dtype=np.float32)
    stack[..., :3] = np.moveaxis(rgb, 0, -1) / np.float32(255.0)
    stack[..., 3] = valid
    return Patch(stack, (col0, row0), (shape[1] / window.width, shape[0] / window.height))


def sample_patch(patch: Patch, image_to_raster: np.ndarray, camera: Camera):
    """Bilinear RGB at every view pixel centre, and where all four read pixels were valid."""
    cols, rows = np.meshgrid(np.arange(camera.width_px) + 0.5, np.arange(camera.height_px) + 0.5)
    at = apply_homography(image_to_raster, np.column_stack([cols.ravel(), rows.ravel()]))
    # Read pixel i has its centre at continuous coordinate i + 0.5 of the read grid.
    r = (at[:, 1] - patch.origin[1]) * patch.scale[1] - 0.5
    c = (at[:, 0] - patch.origin[0]) * patch.scale[0] - 0.5
    r0, c0 = np.floor(r).astype(np.intp), np.floor(c).astype(np.intp)
    n_rows, n_cols = patch.stack.shape[:2]
    inside = (r0 >= 0) & (c0 >= 0) & (r0 + 1 < n_rows) & (c0 + 1 < n_cols)
    r0, c0 = np.clip(r0, 0, n_rows - 2), np.clip(c0, 0, n_cols - 2)
    fr = np.clip(r - r0, 0.0, 1.0).astype(np.float32)[:, None]
    fc = np.clip(c - c0, 0.0, 1.0).astype(np.float32)[:, None]
    # np.take on flat indices gathers several times faster than 2-D fancy indexing.
    flat = patch.stack.reshape(-1, 4)
    at_top_left = r0 * n_cols + c0

    def gather(offset):
        return np.take(flat, at_top_left + offset, axis=0)

    top = gather(0) * (1 - fc) + gather(1) * fc
    bottom = gather(n_cols) * (1 - fc) + gather(n_cols + 1) * fc
    values = top * (1 - fr) + bottom * fr
    inside &= values[:, 3] > 1.0 - 1e-4
    shape = (camera.height_px, camera.width_px)
    return values[:, :3].reshape(*shape, 3), inside.reshape(shape)


def fill_invalid(image: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """Invalid pixels take the colour of the nearest valid one: a smear, never a black hole."""
    if inside.all():
        return image
    _, (near_rows, near_cols) = ndimage.distance_transform_edt(~inside, return_indices=True)
    return image[near_rows, near_cols]


def view_path(stem: str, altitude_m: float, location_id: str, k: int) -> str:
    """Image path relative to the dataset directory."""
    return f"{UAV_DIR}/{stem}/h{altitude_m:g}/{location_id}_{k}.jpg"


@dataclass(frozen=True)
class _Job:
    source: RasterSource
    config: SimulateConfig
    stem: str
    epoch: str
    staging: Path


def _ground_to_raster(dataset, source: RasterSource, frame: Proj, reach_m: float) -> np.ndarray:
    matrix, error = local_ground_to_pixel(frame, dataset.crs, dataset.transform, reach_m)
    if error > MAX_AFFINE_ERROR_PX:
        raise InputError(
            source.path,
            f"its CRS bends by {error:.2f} px across one location's views; "
            "reproject the orthophoto to a local projected CRS (e.g. UTM)",
        )
    return matrix


@dataclass
class RenderedView:
    """One rendered view: RGB in [0, 1] (height, width, 3), where the orthophoto was valid, and
    the ground (east, north) metres of the image corners in the view's local frame."""

    image: np.ndarray
    inside: np.ndarray
    corners_m: np.ndarray

    @property
    def invalid_fraction(self) -> float:
        return 1.0 - float(self.inside.mean())


def render_views(source: RasterSource, camera: Camera, frame: Proj,
                 poses: list[Pose]) -> list[RenderedView | None]:
    """Render ``poses`` (relative to the centre of the local ``frame``) from the orthophoto;
    None for a view that misses the raster.

    Views that need the same decimation share one read of the orthophoto."""
    to_ground = [image_to_ground(camera, pose) for pose in poses]
    corners_m = [apply_homography(matrix, camera.corners_px()) for matrix in to_ground]
    reach = max(float(np.abs(c).max()) for c in corners_m) + 1.0
    with source.open() as dataset:
        ground_to_raster = _ground_to_raster(dataset, source, frame, reach)
        to_raster = [ground_to_raster @ matrix for matrix in to_ground]
        factors = [decimation(matrix, camera) for matrix in to_raster]
        patches = {
            factor: read_patch(dataset, source, np.vstack([
                apply_homography(matrix, camera.corners_px())
                for matrix, f in zip(to_raster, factors) if f == factor
            ]), factor)
            for factor in sorted(set(factors))
        }
    rendered = []
    for matrix, factor, corners in zip(to_raster, factors, corners_m):
        patch = patches[factor]
        if patch is None:
            rendered.append(None)
            continue
        image, inside = sample_patch(patch, matrix, camera)
        rendered.append(RenderedView(image, inside, corners))
    return rendered


def _simulate_location(job: _Job, location: tuple[str, float, float]) -> list[dict]:
    """Render, save (under the staging directory) and describe every view of one location."""
    location_id, lon, lat = location
    config, camera = job.config, job.config.camera()
    frame = local_frame(lon, lat)
    views = [
        (altitude, k, plan_view(config, location_id, altitude, k))
        for altitude in config.altitudes_m
        for k in range(config.views_per_altitude)
    ]
    rendered = render_views(job.source, camera, frame, [plan.pose for _, _, plan in views])
    records = []
    for (altitude, k, plan), view in zip(views, rendered):
        if view is None:
            continue
        image, inside, corners = view.image, view.inside, view.corners_m
        invalid_fraction = view.invalid_fraction
        if invalid_fraction > config.max_invalid_fraction:
            continue
        image = apply_appearance(fill_invalid(image, inside), plan.appearance)
        relative = view_path(job.stem, altitude, location_id, k)
        target = job.staging / Path(relative).relative_to(Path(UAV_DIR) / job.stem)
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(encode_jpeg(image, plan.appearance.jpeg_quality))
        camera_lon, camera_lat = frame(plan.pose.east_m, plan.pose.north_m, inverse=True)
        corner_lon, corner_lat = frame(corners[:, 0], corners[:, 1], inverse=True)
        records.append({
            "tile_id": relative.removesuffix(".jpg"),
            "location_id": location_id,
            "platform": "uav",
            "scale": pd.NA,
            "epoch": job.epoch,
            "altitude_m": float(altitude),
            "heading_deg": plan.pose.heading_deg,
            "gsd_m": gsd_at_centre(camera, plan.pose),
            "lon": float(camera_lon),
            "lat": float(camera_lat),
            "nodata_fraction": round(invalid_fraction, 6),
            "location": relative,
            "tilt_deg": plan.pose.tilt_deg,
            "tilt_azimuth_deg": plan.pose.tilt_azimuth_deg,
            "geometry": Polygon(np.column_stack([corner_lon, corner_lat])),
        })
    return records


def check_view_plan(config: SimulateConfig, locations: int, root: Path, *, force: bool = False) -> None:
    """Stop before rendering when the views would not fit the free disk or are past a sane count."""
    views = locations * len(config.altitudes_m) * config.views_per_altitude
    needed = views * config.width_px * config.height_px * JPEG_BYTES_PER_PIXEL
    summary = f"{views:,} views of {config.width_px}x{config.height_px} px, about {needed / 1e9:.1f} GB"
    if force:
        return
    if views > MAX_PLANNED_TILES:
        raise InputError(root, f"{summary}: more than {MAX_PLANNED_TILES:,}; pass --force if you mean it")
    free = free_disk_bytes(root)
    if needed > free:
        raise InputError(root, f"{summary}, and {free / 1e9:.1f} GB are free there; "
                               "lower --view-px or pass --force")


def _check_location_ids(ids, where: Path) -> None:
    for location_id in ids:
        if not location_id or location_id in (".", "..") or any(c in location_id for c in "/\\"):
            raise InputError(where, f"location_id {location_id!r} cannot be used in a file name")


@holds_lock("directory")
def simulate(
    ortho: str | os.PathLike,
    directory: str | os.PathLike,
    config: SimulateConfig = SimulateConfig(),
    *,
    nodata: float | None = None,
    epoch: str | None = None,
    overwrite: bool = False,
    force: bool = False,
    workers: int = 1,
    progress: bool = False,
) -> SimulateReport:
    """Render every location of the dataset in ``directory`` from ``ortho`` and index the views.

    Views go to ``directory/uav/<ortho stem>/h<altitude>/<location_id>_<k>.jpg``. A second run
    for the same orthophoto (same stem) refuses unless ``overwrite``, which replaces that
    orthophoto's views and rows and keeps every other tile. Locations the orthophoto does not
    cover are skipped and counted; an orthophoto that covers none is an :class:`InputError`.
    ``epoch`` defaults to the orthophoto's date (file name or tags), else its stem.
    """
    index = read_index(directory)
    _check_location_ids(index.locations["location_id"], index_path(directory))
    source = open_source(ortho, nodata)
    stem = source.path.stem
    epoch = epoch or source.epoch
    target = index.root / UAV_DIR / stem
    tiles = index.tiles
    previous_rows = (tiles["platform"] == "uav") & tiles["location"].str.startswith(f"{UAV_DIR}/{stem}/")
    if (previous_rows.any() or target.exists()) and not overwrite:
        raise OutputExists(target, "already holds views of this orthophoto")

    locations = list(zip(index.locations["location_id"], index.locations["lon"], index.locations["lat"]))
    check_view_plan(config, len(locations), index.root, force=force)
    for stale in index.root.glob(f".{UAV_DIR}-{stem}.*.partial"):  # of an interrupted run
        shutil.rmtree(stale, ignore_errors=True)
    # Staged beside the index, so that a failed run leaves no trace under uav/.
    staging = Path(tempfile.mkdtemp(prefix=f".{UAV_DIR}-{stem}.", suffix=".partial", dir=index.root))
    try:
        job = _Job(source, config, stem, epoch, staging)
        per_location = _run(job, locations, workers, progress)
        records = [record for views in per_location for record in views]
        if not records:
            raise InputError(
                source.path,
                f"covers none of the {len(locations)} locations of {index_path(directory)} "
                "(every view would leave the raster or fall on nodata)",
            )
        new_tiles = make_tiles(
            [{k: v for k, v in r.items() if k != "geometry"} for r in records],
            [r["geometry"] for r in records],
        )
        kept = tiles[~previous_rows]
        all_tiles = new_tiles if kept.empty else pd.concat([kept, new_tiles], ignore_index=True)
        meta = {
            f"simulate:{stem}": {
                "ortho": str(source.path.resolve()),
                "epoch": epoch,
                "nodata": nodata,
                **dataclasses.asdict(config),
            }
        }
        publish(staging, target, then=partial(update_index, directory, tiles=all_tiles, meta=meta))
    finally:
        if staging.exists():
            shutil.rmtree(staging)
    planned = len(locations) * len(config.altitudes_m) * config.views_per_altitude
    covered = sum(1 for views in per_location if views)
    return SimulateReport(len(records), planned - len(records), covered, len(locations) - covered, target)


def _run(job: _Job, locations: list, workers: int, progress: bool) -> list[list[dict]]:
    work = partial(_simulate_location, job)
    bar = partial(tqdm, total=len(locations), unit="location", disable=not progress)
    if workers == 1:
        return list(bar(map(work, locations)))
    with ProcessPoolExecutor(max_workers=workers) as pool:
        chunk = max(1, len(locations) // (workers * 8))
        return list(bar(pool.map(work, locations, chunksize=chunk)))
