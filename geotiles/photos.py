"""Real drone photos as UAV views in an index.

A photo sits at the camera's true position, which is usually between grid locations; it joins the
index as a UAV view of its nearest location, with the distance to that location as ``offset_m``.
Its pose comes from its headers (:mod:`geotiles.photo_pose`, whose names are importable from
here too).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import geopandas as gpd
import numpy as np
import pandas as pd
from numpy.typing import ArrayLike
from scipy.spatial import cKDTree

from .errors import InputError
from .geodesy import grid_spacing_m, haversine_m, unit_vectors
from .index import IMAGE_ROOTS, index_path, make_tiles, read_index, update_index
from .outputs import OutputExists, holds_lock
from .photo_pose import (  # noqa: F401 - the pose's names lived here first
    EQUIVALENT_FRAME_WIDTH_MM,
    PHOTO_SUFFIXES,
    PhotoPose,
    check_decodes,
    find_photos,
    ground_rectangle,
    read_pose,
)

MIN_MAX_OFFSET_M = 50.0
MIN_OFF_MAP_M = 10.0
TILE_PREFIX = "photo_"


@dataclass
class PhotoImport:
    tiles: gpd.GeoDataFrame  # the new UAV rows, as written
    skipped: list[str]  # one message per photo left out under skip_bad
    off_map_m: float | None = None  # farther than this from every location: ``off_map``

    @property
    def off_map(self) -> int:
        """Photos kept although no location is near them (a map hole, the map's edge)."""
        return int(self.tiles["off_map"].sum()) if "off_map" in self.tiles else 0


def nearest_locations(locations: gpd.GeoDataFrame, lon: ArrayLike,
                      lat: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Row of the nearest of ``locations`` for each point, and the distance to it in metres."""
    tree = cKDTree(unit_vectors(locations["lon"].to_numpy(), locations["lat"].to_numpy()))
    _, nearest = tree.query(unit_vectors(lon, lat))
    nearest = np.atleast_1d(nearest)
    distance = haversine_m(
        lon, lat, locations["lon"].to_numpy()[nearest], locations["lat"].to_numpy()[nearest]
    )
    return nearest, np.atleast_1d(distance)


def photo_tiles(
    photos: list[Path],
    locations: gpd.GeoDataFrame,
    root: Path,
    *,
    skip_bad: bool = False,
    max_offset_m: float | None = None,
    off_map_m: float | None = None,
) -> PhotoImport:
    """UAV tile rows for ``photos`` attached to their nearest of ``locations``.

    Image paths are stored relative to ``root`` (the index directory); the photos are not copied.
    A photo farther than ``max_offset_m`` from every location is refused (it lies outside the
    region); one farther than ``off_map_m`` is kept with ``off_map`` true: it looks at ground
    the map does not cover (a hole, the edge), and evaluations count it apart.
    """
    poses, skipped = [], []
    for photo in photos:
        try:
            pose = read_pose(photo)
            check_decodes(pose.path)
            poses.append(pose)
        except InputError as exc:
            if not skip_bad:
                raise
            skipped.append(str(exc))
    if not poses:
        return PhotoImport(make_tiles([], []), skipped, off_map_m)
    lon = np.array([p.lon for p in poses])
    lat = np.array([p.lat for p in poses])
    nearest, offset = nearest_locations(locations, lon, lat)
    records, footprints = [], []
    for pose, where, distance in zip(poses, nearest, offset):
        if max_offset_m is not None and distance > max_offset_m:
            fault = InputError(
                pose.path,
                f"{distance:.1f} m from the nearest location (limit {max_offset_m:g} m): "
                "the photo lies outside the dataset's area",
            )
            if not skip_bad:
                raise fault
            skipped.append(str(fault))
            continue
        records.append(_record(pose, locations["location_id"].iloc[where], float(distance), root,
                               off_map=off_map_m is not None and distance > off_map_m))
        footprints.append(pose.footprint())
    return PhotoImport(make_tiles(records, footprints), skipped, off_map_m)


def _record(pose: PhotoPose, location_id: str, distance: float, root: Path, *,
            off_map: bool) -> dict:
    """The tiles row of one photo, a UAV view of ``location_id``, ``distance`` metres away."""
    size = pose.ground_size_m()
    return {
        "tile_id": TILE_PREFIX + pose.path.stem,
        "location_id": location_id,
        "platform": "uav",
        "epoch": pose.date or "",
        "altitude_m": pose.height_above_ground_m,
        "heading_deg": pose.heading_deg,
        "gsd_m": np.nan if size is None else size[0] / pose.width_px,
        "lon": pose.lon,
        "lat": pose.lat,
        "nodata_fraction": 0.0,
        "location": os.path.relpath(pose.path.resolve(), root.resolve()),
        "offset_m": distance,
        "off_map": bool(off_map),
    }


def default_max_offset_m(locations: gpd.GeoDataFrame) -> float:
    """How far from its nearest location a photo of the region can be: the region's own extent
    (the diagonal of its locations' bounds), at least MIN_MAX_OFFSET_M. A photo farther out is
    a mistake (a photo 11,000 km away), not a view; one nearer but off the grid is kept
    (:func:`default_off_map_m`)."""
    lon, lat = locations["lon"].to_numpy(), locations["lat"].to_numpy()
    extent = float(haversine_m(lon.min(), lat.min(), lon.max(), lat.max())) if len(lon) else 0.0
    return max(MIN_MAX_OFFSET_M, extent)


def default_off_map_m(locations: gpd.GeoDataFrame) -> float:
    """Farther than this from its nearest location a photo looks at ground the map does not
    cover (a hole of nodata, the edge): twice the median spacing of the locations, at least
    MIN_OFF_MAP_M (a photo's GPS error). On the Brighton point-cloud orthophoto cut on a 5 m grid
    this flags the six photos over its empty part (20-24 m from every location) and none of
    the twelve over mapped ground (at most 7.5 m)."""
    if len(locations) < 2:
        return MIN_OFF_MAP_M
    spacing = grid_spacing_m(locations["lon"].to_numpy(), locations["lat"].to_numpy())
    return max(MIN_OFF_MAP_M, 2.0 * spacing)


@holds_lock("dataset_dir")
def add_photos(
    photo_dir: str | os.PathLike,
    dataset_dir: str | os.PathLike,
    *,
    skip_bad: bool = False,
    max_offset_m: float | None = None,
    overwrite: bool = False,
) -> PhotoImport:
    """Add every JPEG in ``photo_dir`` to the index of ``dataset_dir`` as a UAV view."""
    index = read_index(dataset_dir)
    if index.locations.empty:
        raise InputError(index_path(dataset_dir), "the index has no locations to attach photos to")
    if max_offset_m is None:
        max_offset_m = default_max_offset_m(index.locations)
    result = photo_tiles(
        find_photos(photo_dir), index.locations, index.root,
        skip_bad=skip_bad, max_offset_m=max_offset_m,
        off_map_m=min(default_off_map_m(index.locations), max_offset_m),
    )
    if result.tiles.empty:
        raise InputError(photo_dir, "no usable photo (all were skipped)")
    existing = index.tiles
    clash = existing["tile_id"].isin(result.tiles["tile_id"])
    if clash.any() and not overwrite:
        names = ", ".join(existing.loc[clash, "tile_id"].head(3))
        raise OutputExists(index_path(dataset_dir),
                           f"already holds {int(clash.sum())} of these photos ({names} ...)")
    tiles = pd.concat([existing[~clash], result.tiles], ignore_index=True)
    update_index(
        dataset_dir,
        tiles=gpd.GeoDataFrame(tiles, geometry="geometry", crs=existing.crs),
        meta={"photos": {"source": os.fspath(photo_dir), "count": len(result.tiles)},
              IMAGE_ROOTS: sorted({*index.meta.get(IMAGE_ROOTS, []),
                                   os.fspath(Path(photo_dir).resolve())})},
    )
    return result
