"""Registration's inputs from files: views turned north-up at their working resolution, the
gallery tiles' pixels and features, and the batch of queries against their retrieved tiles."""

from __future__ import annotations

import dataclasses
import math
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
from PIL import Image

from geotiles.camera import Camera, Pose, apply_homography, ground_to_image
from geotiles.errors import InputError

from ..model.images import check_image_files, north_up

if TYPE_CHECKING:  # for annotations; the functions that use pandas import it themselves
    import os
    from collections.abc import Iterable

    import geopandas as gpd
    import pandas as pd
    from shapely.geometry.base import BaseGeometry

    from geotiles.index import Index
from .features import Features
from .heading import HeadingPriors, corrected_heading, wrap_deg
from .register import _tile_gsd, register_view, size_failure
from .settings import RegisterConfig


@dataclass(frozen=True)
class PreparedView:
    image: np.ndarray  # north-up, resized to the working resolution
    point_px: np.ndarray  # the camera's nadir in it
    gsd_m: float  # ground metres per pixel of ``image``, NaN when unknown
    focal_px: float  # in pixels of ``image``, NaN when unknown
    turned: bool  # turned north-up by a known heading


def nadir_pixel(width: int, height: int, *, focal_px: float, altitude_m: float,
                heading_deg: float, tilt_deg: float, tilt_azimuth_deg: float) -> np.ndarray:
    """Where the ground point below the camera appears in the (unturned) image: the image
    centre for a nadir shot, off it by about f tan(tilt) for a tilted one."""
    hfov = math.degrees(2 * math.atan(width / 2 / focal_px))
    pose = Pose(altitude_m=altitude_m, heading_deg=heading_deg, tilt_deg=tilt_deg,
                tilt_azimuth_deg=tilt_azimuth_deg)
    return apply_homography(ground_to_image(Camera(width, height, hfov), pose), np.zeros((1, 2)))[0]


def prepare_view(path: str | os.PathLike, *, heading_deg: float, altitude_m: float, gsd_m: float,
                 tilt_deg: float = 0.0, tilt_azimuth_deg: float = 0.0,
                 working_gsd_m: float | None = None, turn: bool = True) -> PreparedView:
    """Read a UAV image, turn it north-up by its heading (the crop of
    :func:`g2cl.model.images.north_up`) and resize it to about ``working_gsd_m`` (never enlarged).

    ``gsd_m`` (ground metres per pixel of the file, as the index records) and ``altitude_m``
    give the focal length, hence the nadir pixel of a tilted view and the altitude estimate.
    ``turn`` False keeps the view as it was taken (the dense matcher turns it itself).
    """
    path = Path(path)
    check_image_files([path])
    try:
        with Image.open(path) as image:
            full_width, full_height = image.size
            shrink = 1.0
            if working_gsd_m and np.isfinite(gsd_m) and gsd_m < working_gsd_m:
                shrink = gsd_m / working_gsd_m
                if image.format == "JPEG":  # decode no finer than needed (JPEG's 1/2^n scales)
                    image.draft("RGB", (math.ceil(full_width * shrink), math.ceil(full_height * shrink)))
            image = image.convert("RGB")
    except (OSError, ValueError) as exc:
        raise InputError(path, f"cannot be read as an image ({exc})") from exc
    decoded = image.size[0] / full_width
    focal = altitude_m / gsd_m if np.isfinite(gsd_m) and np.isfinite(altitude_m) else math.nan
    centre = np.array([full_width / 2, full_height / 2])
    point = centre
    tilt = 0.0 if not np.isfinite(tilt_deg) else tilt_deg
    if np.isfinite(focal) and tilt > 0:
        point = nadir_pixel(full_width, full_height, focal_px=focal, altitude_m=altitude_m,
                            heading_deg=heading_deg if np.isfinite(heading_deg) else 0.0,
                            tilt_deg=tilt, tilt_azimuth_deg=tilt_azimuth_deg)
    point = point * decoded
    turned = bool(np.isfinite(heading_deg)) and turn
    if turned:
        width, height = image.size
        side = min(width, height) / math.sqrt(2.0)
        # north_up turns clockwise on screen by the heading about the centre, then crops.
        angle = math.radians(heading_deg)
        offset = point - np.array([width / 2, height / 2])
        rotated = np.array([offset[0] * math.cos(angle) - offset[1] * math.sin(angle),
                            offset[0] * math.sin(angle) + offset[1] * math.cos(angle)])
        left, top = round(width / 2 - side / 2), round(height / 2 - side / 2)
        point = np.array([width / 2, height / 2]) + rotated - np.array([left, top])
        image = north_up(image, heading_deg)
    pixels = np.asarray(image, np.uint8)
    resize = shrink / decoded
    if resize < 1.0:
        size = (max(1, round(pixels.shape[1] * resize)), max(1, round(pixels.shape[0] * resize)))
        resize_x, resize_y = size[0] / pixels.shape[1], size[1] / pixels.shape[0]
        pixels = cv2.resize(pixels, size, interpolation=cv2.INTER_AREA)
        point = point * np.array([resize_x, resize_y])
    else:
        resize_x = 1.0
    factor = decoded * resize_x  # pixels of the working image per pixel of the file
    return PreparedView(pixels, point, gsd_m / factor, focal * factor, turned)


def footprint_corners(geometry: BaseGeometry | None, tile_id: str,
                      where: str | os.PathLike | None) -> np.ndarray:
    """The four corners of a tile's footprint polygon, refusing tiles that have none."""
    if geometry is None or geometry.is_empty or geometry.geom_type != "Polygon":
        raise InputError(where, f"tile {tile_id!r} has no footprint polygon: registration "
                                "needs the ground corners of every gallery tile")
    corners = np.asarray(geometry.exterior.coords, np.float64)
    if len(corners) < 5:
        raise InputError(where, f"tile {tile_id!r}: its footprint is not a quadrilateral")
    return corners[:4]


class TileCache:
    """Gallery tiles' pixels and features, computed once per tile while they are in use: a
    map's local features are a property of the map, as its embeddings are. The ``size`` most
    recently used tiles are kept (a few hundred kB each), so a large gallery stays bounded."""

    def __init__(self, index: Index, gallery: gpd.GeoDataFrame, config: RegisterConfig,
                 size: int = 2048):
        from geotiles.index import index_path

        from .matchers import make_matcher

        self.index, self.gallery, self.config, self.size = index, gallery, config, size
        self.matcher = make_matcher(config)
        self.where = index_path(index.root)
        self._tiles: OrderedDict[int, tuple[np.ndarray, Features, np.ndarray, float]] = (
            OrderedDict())

    def get(self, row: int) -> tuple[np.ndarray, Features, np.ndarray, float]:
        """(pixels, features, footprint corners, ground metres per pixel) of gallery row."""
        if row not in self._tiles:
            tile = self.gallery.iloc[row]
            corners = footprint_corners(tile.geometry, tile["tile_id"], self.where)
            path = self.index.image_path(tile["location"])
            check_image_files([path])
            if not path.is_file():
                raise InputError(path, f"image of gallery tile {tile['tile_id']!r} is missing")
            try:
                with Image.open(path) as image:
                    pixels = np.asarray(image.convert("RGB"), np.uint8)
            except (OSError, ValueError) as exc:
                raise InputError(path, f"cannot be read as an image ({exc})") from exc
            gsd = tile.get("gsd_m", math.nan)
            if not np.isfinite(gsd):
                gsd = _tile_gsd(corners, pixels.shape[1])
            self._tiles[row] = (pixels, self.matcher.features(pixels), corners, float(gsd))
            if len(self._tiles) > self.size:
                self._tiles.popitem(last=False)
        self._tiles.move_to_end(row)
        return self._tiles[row]


# A tilted view registered this far from its prior heading is registered again at the heading
# measured (its nadir pixel moves with the heading).
REFINE_DEG = 1.0
VIEW_COLUMNS = ("image", "heading_deg", "altitude_m", "gsd_m", "tilt_deg", "tilt_azimuth_deg")
TIMING_COLUMNS = ("ms_view", "ms_view_features", "ms_tile_features", "ms_match")


def register_queries(views: pd.DataFrame, tiles: TileCache, ranked: np.ndarray, *,
                     priors: HeadingPriors | None = None, depth: int | None = None,
                     progress: bool = False) -> pd.DataFrame:
    """Register each view against the first ``depth`` (default ``config.k``) gallery rows of
    its ranking (-1: no row; :func:`g2cl.search.rotations.candidate_rows`).

    ``views``: a table with :data:`VIEW_COLUMNS` (``image`` a path; NaN where unknown: no
    heading means the view is used as it is, no altitude or GSD means no scale prior);
    ``tiles``: what the views are registered against: the gallery's tiles (a
    :class:`TileCache`) or windows of the map (a :class:`g2cl.position.map_targets.MapTargets`,
    which registers each view itself); ``ranked``: (Q, D) gallery rows in retrieval order.
    Returns one row per view with the
    :class:`Registration` fields, the winning gallery row (``tile_row``, -1 for none), the
    re-ranked first k rows (``reranked_rows``), the heading the fit measured
    (``corrected_heading_deg``) and the milliseconds of each stage. ``priors`` (one per view,
    :class:`g2cl.position.heading.HeadingPriors`): the rotations each view's fit may have;
    without them a view turned by a heading may turn at most ``config.max_rotation_deg``.
    """
    import pandas as pd
    from tqdm import tqdm

    config = tiles.config
    records = []
    for number, (view, rows) in enumerate(tqdm(
            zip(views.itertuples(index=False), np.asarray(ranked)), total=len(views),
            disable=not progress, desc="registering")):
        rows = rows[: depth or config.k]
        rows = rows[rows >= 0]
        heading = _number(view.heading_deg)
        result, times = _register_one(view, heading, rows, tiles,
                                      _rotation_check(np.isfinite(heading), priors, number, config))
        corrected = (corrected_heading(heading, result.heading_correction_deg)
                     if result.registered else math.nan)
        tilt = _number(view.tilt_deg)
        if result.registered and tilt > 0 and abs(result.heading_correction_deg) > REFINE_DEG:
            # A tilted view's nadir pixel depends on its heading: register again, at the
            # heading measured, against the winning tile.
            again, more = _register_one(view, corrected, rows[[result.tile]], tiles, True)
            times[-1] += sum(more)
            if again.registered:
                corrected = corrected_heading(corrected, again.heading_correction_deg)
                result = dataclasses.replace(
                    again, tile=result.tile, heading_correction_deg=float(wrap_deg(
                        corrected - (heading if np.isfinite(heading) else 0.0))),
                    verified_inliers=result.verified_inliers, reranked=result.reranked)
        record = {name: getattr(result, name) for name in (
            "registered", "lon", "lat", "heading_correction_deg", "scale", "altitude_m",
            "inliers", "matches", "inlier_share", "failure", "gsd_m")}
        record["corrected_heading_deg"] = corrected
        record["tile_row"] = int(rows[result.tile]) if result.registered else -1
        record["reranked_rows"] = rows[list(result.reranked)]
        record.update(zip(TIMING_COLUMNS, times))
        records.append(record)
    return pd.DataFrame.from_records(records)


def _register_one(view, heading: float, rows: np.ndarray, tiles: TileCache, check):
    """register_view of one view turned by ``heading`` against gallery ``rows``; returns the
    Registration and the milliseconds of each stage (:data:`TIMING_COLUMNS`)."""
    if not isinstance(tiles, TileCache):  # windows of the map (g2cl.position.map_targets)
        return tiles.register(view, heading, rows, check)
    config = tiles.config
    started = time.perf_counter()
    tile_gsds = [tiles.gallery.iloc[row].get("gsd_m", math.nan) for row in rows]
    finite = [g for g in tile_gsds if np.isfinite(g)]
    prepared = prepare_view(view.image, heading_deg=heading,
                            altitude_m=_number(view.altitude_m), gsd_m=_number(view.gsd_m),
                            tilt_deg=_number(view.tilt_deg),
                            tilt_azimuth_deg=_number(view.tilt_azimuth_deg),
                            working_gsd_m=min(finite) if finite else None)
    viewed = time.perf_counter()
    # A view too small to register is not registered (register_view says why): no features.
    usable = not size_failure(prepared.image)
    view_features = tiles.matcher.features(prepared.image) if usable else None
    featured = time.perf_counter()
    cached = [tiles.get(int(row)) for row in rows]
    tiled = time.perf_counter()
    expected = [prepared.gsd_m / gsd if np.isfinite(prepared.gsd_m) else None
                for _, _, _, gsd in cached]
    result = register_view(
        prepared.image, prepared.point_px, [c[0] for c in cached], [c[2] for c in cached],
        expected_scales=expected, check_rotation=check,
        focal_px=prepared.focal_px if np.isfinite(prepared.focal_px) else None,
        tile_features=[c[1] for c in cached], view_features=view_features, config=config,
        matcher=tiles.matcher)
    done = time.perf_counter()
    return result, list(np.array([viewed - started, featured - viewed, tiled - featured,
                                  done - tiled]) * 1e3)


def _rotation_check(turned: bool, priors: HeadingPriors | None, row: int,
                    config: RegisterConfig):
    """What register_view's ``check_rotation`` is for one view (see register_queries)."""
    if not turned or priors is None:
        return turned
    return lambda rotation: priors.allows(rotation, row, config.max_rotation_deg)


def _number(value) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


def uav_views(index: Index, view_ids: Iterable[str]) -> pd.DataFrame:
    """:data:`VIEW_COLUMNS` of UAV views of the index by tile_id, image paths made absolute."""
    import pandas as pd

    uav = index.uav().set_index("tile_id")
    rows = uav.loc[list(view_ids)]
    table = pd.DataFrame({"image": [index.image_path(p) for p in rows["location"]]})
    for column in VIEW_COLUMNS[1:]:
        table[column] = (rows[column].to_numpy(np.float64) if column in rows.columns
                         else np.full(len(rows), np.nan))
    return table


def photo_views(image_paths: Iterable[str | os.PathLike], headings: Iterable[float]) -> pd.DataFrame:
    """:data:`VIEW_COLUMNS` of image files: height above ground and GSD from their EXIF and
    DJI XMP where they have them (NaN otherwise: a simulated view, a screenshot), with or
    without GPS, ``headings`` as given, nadir assumed."""
    import pandas as pd

    from geotiles.photo_pose import read_pose

    rows = []
    for path, heading in zip(image_paths, headings):
        altitude = gsd = math.nan
        pose = read_pose(path, require_gps=False)
        if pose.ground_size_m() is not None:
            altitude = pose.height_above_ground_m
            gsd = pose.ground_size_m()[0] / pose.width_px
        rows.append({"image": Path(path), "heading_deg": heading, "altitude_m": altitude,
                     "gsd_m": gsd, "tilt_deg": 0.0, "tilt_azimuth_deg": 0.0})
    return pd.DataFrame(rows, columns=list(VIEW_COLUMNS))
