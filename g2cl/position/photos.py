"""The query images of a localisation: the files named, their EXIF/XMP pose and the heading that
turns each north-up."""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from geotiles.errors import InputError, literal
from geotiles.geodesy import haversine_m
from geotiles.index import reported_heading
from geotiles.photo_pose import read_pose

from ..search.positions import position_errors

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

    from geotiles.index import Index

# Columns of photo_poses.
POSE_COLUMNS = ("gps_lon", "gps_lat", "heading_deg", "altitude_m", "hfov_deg")


def check_image_paths(image_paths: Iterable[Path]) -> None:
    """Refuse the first path that is no file."""
    for path in image_paths:
        if not Path(path).is_file():
            raise InputError(path, "no such image file")


def photo_poses(image_paths: Sequence[str | os.PathLike]) -> tuple[np.ndarray, list[str]]:
    """((N, 5) per image, as POSE_COLUMNS: lon, lat, heading, height above ground and horizontal
    field of view from its EXIF and DJI XMP, NaN where absent; each image's EXIF
    DateTimeOriginal, ISO 8601 and local (EXIF has no zone), '' where it has none).

    Only the GPS position is the truth (the error of a fix); the rest is the camera's own record,
    which a GPS-denied UAV keeps, so it is read alike from photos with and without GPS. A
    simulated view or a screenshot has none of it and is still localised. The heading (the
    camera's yaw, from its compass) turns the photo north-up for a model trained that way. A
    file that is not an image is refused here, before anything asks for its heading.
    """
    poses, times = np.full((len(image_paths), len(POSE_COLUMNS)), np.nan), []
    for row, path in enumerate(image_paths):
        pose = read_pose(path, require_gps=False)
        fov = pose.horizontal_fov_deg()
        poses[row] = [np.nan if value is None else value for value in (
            pose.lon, pose.lat, pose.heading_deg, pose.height_above_ground_m, fov)]
        times.append(pose.taken_at or "")
    return poses, times


def index_headings(index: Index, image_paths: Sequence[str | os.PathLike]) -> np.ndarray:
    """The heading an index holds for each image that is one of its UAV views (a simulated view
    or frame of this toolkit, a photo added by ``geotiles photos``), as its metadata reports it
    (:func:`geotiles.index.reported_heading`); NaN for any other image."""
    uav = index.uav()
    root = os.path.realpath(index.root)
    relative = [os.path.relpath(os.path.realpath(p), root) for p in image_paths]
    known = pd.Series(reported_heading(uav), index=uav["location"].to_numpy())
    known = known[~known.index.duplicated()]
    return known.reindex(relative).to_numpy(np.float64, na_value=np.nan)


def query_headings(image_paths: Sequence[str | os.PathLike], poses: np.ndarray,
                   headings: ArrayLike | None = None, *, north_up: bool,
                   unrotated: bool = False) -> np.ndarray:
    """The bearing each image is turned north-up by: ``headings`` (per image, NaN for none)
    where given, else its DJI XMP yaw. For a model trained north-up an image with neither is
    an error, unless ``unrotated`` says such images are north-up already (used as they are)."""
    if not north_up:
        return np.full(len(image_paths), np.nan)
    used = poses[:, 2].copy()
    if headings is not None:
        given = np.asarray(headings, dtype=np.float64)
        used = np.where(np.isfinite(given), given, used)
    refuse_missing_headings(image_paths, used, unrotated=unrotated)
    return used


HEADINGS_COLUMNS = ("image", "heading_deg")
HEADINGS_OPTIONAL = ("heading_sigma_deg",)


def headings_csv(path: str | os.PathLike,
                 image_paths: Sequence[str | os.PathLike]) -> tuple[np.ndarray, np.ndarray]:
    """(headings, sigmas) per image from a CSV ``image,heading_deg[,heading_sigma_deg]``: an
    image is named by its path (relative to the CSV's folder) or its file name; an empty cell
    is "not known" (the image's own heading, the default sigma), NaN where the CSV does not
    name the image. Every value is checked as ``--heading`` and ``--heading-sigma`` are."""
    from .sequences import FRAME_VALUES, read_number_columns

    path = Path(path)
    table = read_number_columns(path, HEADINGS_COLUMNS, HEADINGS_OPTIONAL, FRAME_VALUES,
                                expected="image,heading_deg[,heading_sigma_deg]")
    names = [str(p) for p in table["image"]]
    by_path = {os.path.realpath(path.parent / name): row for row, name in enumerate(names)}
    by_name: dict[str, int | None] = {}
    for row, name in enumerate(names):
        key = Path(name).name
        by_name[key] = None if key in by_name else row  # a name listed twice is ambiguous
    headings, sigmas = np.full(len(image_paths), np.nan), np.full(len(image_paths), np.nan)
    for number, image in enumerate(image_paths):
        row = by_path.get(os.path.realpath(image), by_name.get(Path(image).name))
        if row is not None:
            headings[number] = table["heading_deg"][row]
            sigmas[number] = table["heading_sigma_deg"][row]
    return headings, sigmas


def refuse_missing_headings(image_paths: Sequence[str | os.PathLike], headings: np.ndarray, *,
                            unrotated: bool, why: str = "no DJI XMP yaw",
                            given: str = "headings=...") -> None:
    """For a model trained north-up: refuse the first image whose heading is NaN, unless
    ``unrotated`` says such images are north-up already. ``why``: what such an image lacks;
    ``given``: how the caller gives a heading, in Python's words (a command line names its
    --heading instead)."""
    missing = np.flatnonzero(~np.isfinite(np.asarray(headings, dtype=np.float64)))
    if not len(missing) or unrotated:
        return
    raise InputError(image_paths[int(missing[0])], f"no usable heading ({literal(why)}) and the model "
                     "was trained north-up; give it with {headings}, or pass {unrotated} if the "
                     "image is north-up already",
                     arguments={"headings": given, "unrotated": "unrotated=True"})


def with_photo_columns(table: pd.DataFrame, image_paths: Iterable[str | os.PathLike], poses: np.ndarray,
                       used_headings: np.ndarray, times: Sequence[str]) -> pd.DataFrame:
    """``image`` and its EXIF ``time`` first; then the heading used, the EXIF pose and, with
    GPS, the error."""
    table.insert(0, "image", [os.fspath(p) for p in image_paths])
    table.insert(1, "time", list(times))
    gps = poses[:, :2]
    table["heading_deg"] = used_headings
    table["gps_lon"], table["gps_lat"] = gps[:, 0], gps[:, 1]
    table["altitude_m"], table["hfov_deg"] = poses[:, 3], poses[:, 4]
    known = np.isfinite(gps).all(axis=1)
    table["error_m"] = np.nan
    if known.any():
        table.loc[known, "error_m"] = position_errors(
            table.loc[known, ["lon", "lat"]].to_numpy(), gps[known])
    return table


def outside_extent(poses: np.ndarray, extent: tuple[float, float, float, float]) -> np.ndarray:
    """Rows whose EXIF GPS lies outside the (west, south, east, north) extent of the gallery."""
    west, south, east, north = extent
    lon, lat = poses[:, 0], poses[:, 1]
    known = np.isfinite(lon) & np.isfinite(lat)
    return np.flatnonzero(known & ~((lon >= west) & (lon <= east) & (lat >= south) & (lat <= north)))


def extent_warnings(image_paths: Sequence[str | os.PathLike], poses: np.ndarray,
                    extent: tuple[float, float, float, float], tile_lonlat: np.ndarray) -> list[str]:
    """One line per photo whose EXIF GPS lies outside the gallery: probably the wrong map."""
    lines = []
    for row in outside_extent(poses, extent):
        nearest = haversine_m(tile_lonlat[:, 0], tile_lonlat[:, 1], poses[row, 0], poses[row, 1]).min()
        away = f"{nearest / 1000:.1f} km" if nearest >= 1000 else f"{nearest:.0f} m"
        lines.append(f"{image_paths[row]}: its EXIF GPS {poses[row, 0]:.6f},{poses[row, 1]:.6f} "
                     f"lies outside the gallery's extent, {away} from its nearest tile")
    return lines
