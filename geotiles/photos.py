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
from .geodesy import haversine_m, unit_vectors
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
TILE_PREFIX = "photo_"


@dataclass
class PhotoImport:
    tiles: gpd.GeoDataFrame  # the new UAV rows, as written
    skipped: list[str]  # one message per photo left out under skip_bad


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
) -> PhotoImport:
    """UAV tile rows for ``photos`` attached to their nearest of ``locations``.

    Image paths are stored relative to ``root`` (the index directory); the photos are not copied.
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
        return PhotoImport(make_tiles([], []), skipped)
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
        size = pose.ground_size_m()
        records.append(
            {
                "tile_id": TILE_PREFIX + pose.path.stem,
                "location_id": locations["location_id"].iloc[where],
                "platform": "uav",
                "epoch": pose.date or "",
                "altitude_m": pose.height_above_ground_m,
                "heading_deg": pose.heading_deg,
                "gsd_m": np.nan if size is None else size[0] / pose.width_px,
                "lon": pose.lon,
                "lat": pose.lat,
                "nodata_fraction": 0.0,
                "location": os.path.relpath(pose.path.resolve(), root.resolve()),
                "offset_m": float(distance),
            }
        )
        footprints.append(pose.footprint())
    return PhotoImport(make_tiles(records, footprints), skipped)


def default_max_offset_m(locations: gpd.GeoDataFrame) -> float:
    """How far from its nearest location a photo of the dataset's area can be: twice the
    median spacing of the locations, at least MIN_MAX_OFFSET_M (a photo 11,000 km away is a
    mistake, not a view)."""
    if len(locations) < 2:
        return MIN_MAX_OFFSET_M
    points = unit_vectors(locations["lon"].to_numpy(), locations["lat"].to_numpy())
    _, nearest = cKDTree(points).query(points, k=2)
    lon, lat = locations["lon"].to_numpy(), locations["lat"].to_numpy()
    spacing = np.median(haversine_m(lon, lat, lon[nearest[:, 1]], lat[nearest[:, 1]]))
    return max(MIN_MAX_OFFSET_M, 2.0 * float(spacing))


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
