"""Simulated UAV views: what a camera over each location of a dataset would see of an orthophoto.

The orthophoto may differ from the satellite rasters in source, date and resolution; that
difference is the cross-platform, cross-time gap the retrieval model must bridge. Each view is
rendered by :func:`geotiles.render.render_views` (one homography from image pixels to
orthophoto pixels, see :mod:`geotiles.render`).

Randomness (heading, tilt, jitter, appearance) comes from a generator seeded by (seed,
location_id, altitude, view number), so a view is the same whatever the order, subset or
number of workers it was made with.
"""

from __future__ import annotations

import hashlib
import math
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .appearance import Appearance, AppearanceRanges, appearance_setting, draw_appearance
from .camera import DEFAULT_HFOV_DEG, Camera, Pose, check_horizon
from .errors import InputError
from .index import index_path, read_index, update_index, with_tiles_replaced
from .limits import MAX_ALTITUDE_M, MAX_PLANNED_TILES, MAX_SEED, MAX_VIEW_PX, MAX_VIEWS_PER_ALTITUDE
from .outputs import OutputExists, free_disk_bytes, holds_lock, staged_subtree
from .raster import RasterSource, open_source
from .render import (  # noqa: F401 - fill_invalid, local_ground_to_pixel: their old home
    fill_invalid,
    local_frame,
    local_ground_to_pixel,
    ortho_meta,
    render_views,
    save_view,
    view_record,
)
from .settings import check_settings, setting

DEFAULT_SIZE = (512, 384)
JPEG_BYTES_PER_PIXEL = 0.5  # disk estimate of a view saved as JPEG at q95
UAV_DIR = "uav"
# A camera this far off its location sees another location: a jitter is metres, not kilometres.
MAX_JITTER_M = 1_000.0


@dataclass(frozen=True)
class SimulateConfig:
    """How views are drawn. ``heading_deg=None`` draws a heading per view, uniform in [0, 360).

    Tilt is uniform in [0, max_tilt_deg] towards a uniform bearing (gimbals hold nadir to a
    few degrees); the jitter offset is uniform over a disc of radius ``jitter_m``. Out-of-range
    values are an :class:`InputError` on construction.
    """

    altitudes_m: tuple[float, ...] = setting(
        (80.0, 90.0, 100.0), "Heights above ground, comma-separated.", unit="m", low=0,
        low_open=True, high=MAX_ALTITUDE_M, flag="--altitudes")
    views_per_altitude: int = setting(
        1, "Views of each location at each altitude, each with its own random draws.", low=1,
        high=MAX_VIEWS_PER_ALTITUDE)
    width_px: int = setting(DEFAULT_SIZE[0], "Image width.", unit="px", low=8, high=MAX_VIEW_PX,
                            option=False)
    height_px: int = setting(DEFAULT_SIZE[1], "Image height.", unit="px", low=8, high=MAX_VIEW_PX,
                             option=False)
    hfov_deg: float = setting(
        DEFAULT_HFOV_DEG, "Horizontal field of view: a 24 mm-equivalent drone lens (DJI "
        "Mini/Air/Mavic class, ~84 deg diagonal) on a 4:3 frame.", unit="deg", low=0, high=180,
        low_open=True, high_open=True, flag="--hfov")
    heading_deg: float | None = setting(
        None, "Compass bearing of the image top [default: random per view].", unit="deg",
        low=-360, high=360, flag="--heading")
    max_tilt_deg: float = setting(3.0, "Largest random off-nadir tilt.", unit="deg", low=0,
                                  high=90, flag="--max-tilt")
    jitter_m: float = setting(
        0.0, "Largest random horizontal offset of the camera from the location centre.",
        unit="m", low=0, high=MAX_JITTER_M)
    max_invalid: float = setting(
        0.01, "Skip a view when more than this share of it is off the raster or nodata.", low=0,
        high=1, high_open=True)
    seed: int = setting(0, "Seed of the random draws.", low=0, high=MAX_SEED)
    appearance: AppearanceRanges = appearance_setting("view")

    def __post_init__(self) -> None:
        check_settings(self)
        check_horizon(self.camera(), self.max_tilt_deg)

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
        if view is None or view.invalid_fraction > config.max_invalid:
            continue
        relative = view_path(job.stem, altitude, location_id, k)
        save_view(view, plan.appearance, job.staging / Path(relative).relative_to(Path(UAV_DIR) / job.stem))
        camera_lon, camera_lat = frame(plan.pose.east_m, plan.pose.north_m, inverse=True)
        records.append(view_record(relative, location_id, job.epoch, camera, plan.pose, view, frame,
                                   (camera_lon, camera_lat)))
    return records


def check_view_plan(config: SimulateConfig, locations: int, root: Path, *, force: bool = False) -> None:
    """Stop before rendering when the views would not fit the free disk or are past a sane count."""
    views = locations * len(config.altitudes_m) * config.views_per_altitude
    needed = views * config.width_px * config.height_px * JPEG_BYTES_PER_PIXEL
    summary = f"{views:,} views of {config.width_px}x{config.height_px} px, about {needed / 1e9:.1f} GB"
    if force:
        return
    if views > MAX_PLANNED_TILES:
        raise InputError(root, f"{summary}: more than {MAX_PLANNED_TILES:,}; pass {{force}} if you "
                               "mean it", arguments={"force": "force=True"})
    free = free_disk_bytes(root)
    if needed > free:
        raise InputError(root, f"{summary}, and {free / 1e9:.1f} GB are free there; "
                               "lower {size} or pass {force}",
                         arguments={"size": "width_px and height_px", "force": "force=True"})


def _check_location_ids(ids, where: Path) -> None:
    for location_id in ids:
        if not location_id or location_id in (".", "..") or any(c in location_id for c in "/\\"):
            raise InputError(where, f"location_id {location_id!r} cannot be used in a file name")



@holds_lock("directory")
def simulate(ortho: str | os.PathLike, directory: str | os.PathLike,
             config: SimulateConfig = SimulateConfig(), *, nodata: float | None = None,
             epoch: str | None = None, overwrite: bool = False, force: bool = False,
             workers: int = 1, progress: bool = False) -> SimulateReport:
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
    owned = f"{UAV_DIR}/{stem}"
    tiles = index.tiles
    previous_rows = (tiles["platform"] == "uav") & tiles["location"].str.startswith(f"{owned}/")
    if (previous_rows.any() or (index.root / owned).exists()) and not overwrite:
        raise OutputExists(index.root / owned, "already holds views of this orthophoto")

    locations = list(zip(index.locations["location_id"], index.locations["lon"], index.locations["lat"]))
    check_view_plan(config, len(locations), index.root, force=force)
    # Staged beside the index, so that a failed run leaves no trace under uav/.
    with staged_subtree(index.root, owned) as staged:
        per_location = _run(_Job(source, config, stem, epoch, staged.folder), locations, workers, progress)
        records = [record for views in per_location for record in views]
        if not records:
            raise InputError(
                source.path,
                f"covers none of the {len(locations)} locations of {index_path(directory)} "
                "(every view would leave the raster or fall on nodata)",
            )
        staged.then(partial(update_index, directory, tiles=with_tiles_replaced(tiles, previous_rows, records),
                            meta={f"simulate:{stem}": ortho_meta(source, epoch, nodata, config)}))
    planned = len(locations) * len(config.altitudes_m) * config.views_per_altitude
    covered = sum(1 for views in per_location if views)
    return SimulateReport(len(records), planned - len(records), covered, len(locations) - covered,
                          index.root / owned)


def _run(job: _Job, locations: list, workers: int, progress: bool) -> list[list[dict]]:
    work = partial(_simulate_location, job)
    bar = partial(tqdm, total=len(locations), unit="location", disable=not progress)
    if workers == 1:
        return list(bar(map(work, locations)))
    with ProcessPoolExecutor(max_workers=workers) as pool:
        chunk = max(1, len(locations) // (workers * 8))
        return list(bar(pool.map(work, locations, chunksize=chunk)))
