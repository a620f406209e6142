"""Registration: a north-up UAV view matched to its retrieved gallery tiles by local features,
which turns "the top-1 tile" into a position finer than the gallery's grid.

Per (view, tile): SIFT features (OpenCV) on both, nearest neighbours kept when they pass the
ratio test and are mutual, and a 4-DOF similarity (rotation, uniform scale, translation) fitted
with RANSAC (``cv2.estimateAffinePartial2D``; OpenCV's USAC flags are refused by this estimator).
A fit is *plausible* only with enough inliers, a scale within the altitude prior, a rotation
within the heading uncertainty (for a view turned north-up by its compass) and inliers spread
over the view rather than packed in a corner. The plausible tile with the most inliers wins; the
view's position pixel goes through the similarity into that tile and through the tile's
footprint (pixel corners to ground corners, an affine fitted in local metres around the tile)
to lon/lat. When no tile gives a plausible fit the query is *not registered*, and the retrieval
estimate stands: callers say so, they never pass it off as registered.

Pixel coordinates are continuous, origin at the top-left corner of the top-left pixel (as in
:mod:`geotiles.camera`); OpenCV's keypoints count from pixel centres and are shifted by half a
pixel on the way in. Angles: ``rotation_deg`` of a fit is clockwise on screen (x right, y down)
from view to tile, which for a north-up view is how far its heading was short: the corrected
heading is the used heading plus the rotation.

The functions below :func:`register_view` take plain arrays; :func:`register_queries` is the
glue that reads images and footprints from an index for ``g2cl evaluate`` and ``g2cl localise``.
"""

from __future__ import annotations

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
from geotiles.geodesy import haversine_m, to_local as local_transformer

from .data import north_up

if TYPE_CHECKING:  # for annotations; the functions that use pandas import it themselves
    import pandas as pd

MATCHERS = ("sift",)
# Anything smaller than this (after turning north-up and resizing) has too few SIFT octaves to
# give a trustworthy fit.
MIN_VIEW_PX = 32


@dataclass(frozen=True)
class RegisterConfig:
    """Settings of the registration; the defaults were set before any measurement (not tuned on
    the benchmark regions), from the geometry of the problem:

    - ``ratio`` 0.8: Lowe's ratio test value.
    - ``ransac_px`` 3: tile pixels; a few pixels of residual leave room for small tilts and the
      blur of a coarser map.
    - ``min_inliers`` 12: six times the two points that fix a similarity, so that a chance
      alignment of a few wrong mutual matches cannot pass.
    - ``scale_tolerance`` 0.25: the altitude prior (barometer or plan) may be 25 % off.
    - ``max_rotation_deg`` 10: a compass is good to a few degrees.
    - ``min_spread`` 0.03: the inliers' convex hull covers at least 3 % of the view.
    - ``agree_m`` 2: fits that place the view this close verify the same position
      (:func:`reranked_order`); added after the first banepa-xp run, where the larger tile of
      a neighbouring location often won on inliers.
    """

    matcher: str = "sift"
    k: int = 5
    ratio: float = 0.8
    max_features: int = 4000
    ransac_px: float = 3.0
    min_inliers: int = 12
    scale_tolerance: float = 0.25
    max_rotation_deg: float = 10.0
    min_spread: float = 0.03
    agree_m: float = 2.0

    def __post_init__(self):
        if self.matcher not in MATCHERS:
            raise InputError(None, f"unknown matcher {self.matcher!r}: available are "
                                   f"{', '.join(MATCHERS)} (LightGlue is not implemented)")
        if self.k < 1:
            raise InputError(None, f"--register-k must be at least 1, not {self.k}")


@dataclass(frozen=True)
class Features:
    points: np.ndarray  # (N, 2) float32, continuous pixel coordinates
    descriptors: np.ndarray  # (N, D) float32


def sift_features(image: np.ndarray, max_features: int) -> Features:
    """SIFT keypoints and descriptors of an RGB or grey uint8 image."""
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    keypoints, descriptors = cv2.SIFT_create(nfeatures=max_features).detectAndCompute(grey, None)
    if descriptors is None:
        return Features(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32))
    points = np.array([k.pt for k in keypoints], np.float32).reshape(-1, 2) + 0.5
    return Features(points, descriptors)


def mutual_ratio_matches(a: np.ndarray, b: np.ndarray, ratio: float) -> np.ndarray:
    """(M, 2) index pairs (row of a, row of b) that pass the ratio test and are mutual nearest
    neighbours in L2."""
    if len(a) < 2 or len(b) < 2:
        return np.zeros((0, 2), np.intp)
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    best_in_a = np.array([m.trainIdx for m in matcher.match(b, a)])
    pairs = [(m.queryIdx, m.trainIdx) for m, n in matcher.knnMatch(a, b, k=2)
             if m.distance < ratio * n.distance and best_in_a[m.trainIdx] == m.queryIdx]
    return np.array(pairs, np.intp).reshape(-1, 2)


def hull_share(points: np.ndarray, width: float, height: float) -> float:
    """Area of the points' convex hull as a share of the width x height frame."""
    if len(points) < 3:
        return 0.0
    hull = cv2.convexHull(points.astype(np.float32))
    return float(cv2.contourArea(hull)) / (width * height)


@dataclass(frozen=True)
class TileMatch:
    """The fit of one view against one tile; ``failure`` is '' for a plausible fit."""

    matches: int
    inliers: int
    scale: float  # tile pixels per view pixel
    rotation_deg: float  # clockwise on screen, view to tile
    spread: float
    matrix: np.ndarray | None  # 2x3, view pixel -> tile pixel
    failure: str

    @property
    def plausible(self) -> bool:
        return not self.failure

    @property
    def verified_inliers(self) -> int:
        """The inliers that count for re-ranking: none for an implausible fit."""
        return self.inliers if self.plausible else 0


def match_tile(view: Features, view_size: tuple[int, int], tile: Features, *,
               expected_scale: float | None, check_rotation: bool,
               config: RegisterConfig) -> TileMatch:
    """Fit and judge the similarity taking ``view`` onto ``tile``.

    ``view_size``: (width, height) of the view; ``expected_scale``: tile pixels per view pixel
    that the altitude prior predicts (None: no prior, any scale from 1/8 to 8 is accepted);
    ``check_rotation``: whether the view was turned north-up by a known heading.
    """
    pairs = mutual_ratio_matches(view.descriptors, tile.descriptors, config.ratio)
    if len(pairs) < max(3, config.min_inliers):
        return TileMatch(len(pairs), 0, math.nan, math.nan, 0.0, None,
                         f"{len(pairs)} matches, fewer than {config.min_inliers}")
    source, target = view.points[pairs[:, 0]], tile.points[pairs[:, 1]]
    matrix, mask = cv2.estimateAffinePartial2D(
        source, target, method=cv2.RANSAC, ransacReprojThreshold=config.ransac_px,
        maxIters=5000, confidence=0.999, refineIters=10)
    if matrix is None:
        return TileMatch(len(pairs), 0, math.nan, math.nan, 0.0, None, "no similarity fits")
    inliers = mask.ravel().astype(bool)
    scale = float(math.hypot(matrix[0, 0], matrix[1, 0]))
    rotation = float(math.degrees(math.atan2(matrix[1, 0], matrix[0, 0])))
    spread = hull_share(source[inliers], *view_size)
    low, high = (1 / 8, 8.0) if expected_scale is None else (
        expected_scale * (1 - config.scale_tolerance), expected_scale * (1 + config.scale_tolerance))
    failure = ""
    if inliers.sum() < config.min_inliers:
        failure = f"{int(inliers.sum())} inliers, fewer than {config.min_inliers}"
    elif not low <= scale <= high:
        failure = f"scale {scale:.3f} outside the altitude prior [{low:.3f}, {high:.3f}]"
    elif check_rotation and abs(rotation) > config.max_rotation_deg:
        failure = f"rotation {rotation:.1f} deg beyond the heading uncertainty"
    elif spread < config.min_spread:
        failure = f"inliers cover {spread:.1%} of the view, packed in one place"
    return TileMatch(len(pairs), int(inliers.sum()), scale, rotation, spread, matrix, failure)


def tile_point_lonlat(corners_lonlat: np.ndarray, tile_size: tuple[int, int],
                      point_px: np.ndarray) -> tuple[float, float]:
    """lon/lat of a tile pixel, from the tile's footprint corners (top-left, top-right,
    bottom-right, bottom-left, as ``geotiles cut`` writes them), in a transverse Mercator
    centred on the tile: there, metres are ground metres and the north-up tile is an affine
    image of them."""
    corners_lonlat = np.asarray(corners_lonlat, np.float64)[:4]
    to_local = local_transformer(*corners_lonlat.mean(axis=0))  # one per tile, cached
    east, north = to_local.transform(corners_lonlat[:, 0], corners_lonlat[:, 1])
    width, height = tile_size
    pixels = np.array([[0, 0, 1], [width, 0, 1], [width, height, 1], [0, height, 1]], np.float64)
    affine, *_ = np.linalg.lstsq(pixels, np.column_stack([east, north]), rcond=None)
    point_east, point_north = np.array([*point_px, 1.0]) @ affine
    lon, lat = to_local.transform(point_east, point_north, direction="INVERSE")
    return float(lon), float(lat)


@dataclass(frozen=True)
class Registration:
    """The outcome for one view. Without a plausible fit ``registered`` is False, ``tile`` is
    -1, the position and pose fields are NaN and ``failure`` says why the best tile failed."""

    registered: bool
    tile: int  # position of the winning tile in the list given
    lon: float
    lat: float
    heading_correction_deg: float
    scale: float
    altitude_m: float
    inliers: int
    matches: int
    inlier_share: float
    failure: str
    verified_inliers: tuple[int, ...]  # per tile given
    reranked: tuple[int, ...]  # the tiles given, re-ranked (see :func:`reranked_order`)


def register_view(view: np.ndarray, point_px, tiles: list[np.ndarray], tile_corners_lonlat,
                  *, expected_scales=None, check_rotation: bool = True,
                  focal_px: float | None = None, tile_features: list[Features] | None = None,
                  config: RegisterConfig = RegisterConfig(),
                  view_features: Features | None = None) -> Registration:
    """Register a north-up ``view`` (H x W x 3 uint8) against ``tiles`` (north-up images) and
    place its pixel ``point_px`` (e.g. the camera's nadir) on the ground.

    ``tile_corners_lonlat``: per tile, its footprint corners (see :func:`tile_point_lonlat`);
    ``expected_scales``: per tile, the tile pixels per view pixel the altitude prior predicts
    (None entries or None: no prior); ``focal_px``: the view's focal length in its own pixels,
    which turns the fitted scale into an altitude (nadir view over flat ground).
    ``tile_features`` / ``view_features``: precomputed features (a gallery's may be cached).
    """
    height, width = view.shape[:2]
    if min(width, height) < MIN_VIEW_PX:
        raise InputError(None, f"view of {width}x{height} px is too small to register "
                               f"(at least {MIN_VIEW_PX} px a side)")
    if view_features is None:
        view_features = sift_features(view, config.max_features)
    if tile_features is None:
        tile_features = [sift_features(tile, config.max_features) for tile in tiles]
    if expected_scales is None:
        expected_scales = [None] * len(tiles)
    fits = [match_tile(view_features, (width, height), features, expected_scale=expected,
                       check_rotation=check_rotation, config=config)
            for features, expected in zip(tile_features, expected_scales)]
    verified = tuple(fit.verified_inliers for fit in fits)
    if not fits:
        return Registration(False, -1, math.nan, math.nan, math.nan, math.nan, math.nan, 0, 0,
                            math.nan, "no tiles", verified, ())
    if max(verified) == 0:
        best = max(fits, key=lambda fit: (fit.inliers, fit.matches))
        return Registration(False, -1, math.nan, math.nan, math.nan, math.nan, math.nan,
                            best.inliers, best.matches, math.nan, best.failure, verified,
                            tuple(range(len(fits))))
    point = np.array([*np.asarray(point_px, np.float64), 1.0])
    fixes = [tile_point_lonlat(np.asarray(corners), (tile.shape[1], tile.shape[0]),
                               fit.matrix @ point) if fit.plausible else (math.nan, math.nan)
             for fit, tile, corners in zip(fits, tiles, tile_corners_lonlat)]
    winner = int(np.argmax(verified))  # first of the best: retrieval order breaks ties
    fit = fits[winner]
    lon, lat = fixes[winner]
    agrees = haversine_m(*np.array(fixes).T, lon, lat) <= config.agree_m
    centres = np.array([np.asarray(corners)[:4].mean(axis=0) for corners in tile_corners_lonlat])
    from_centre = np.where(agrees, haversine_m(centres[:, 0], centres[:, 1], lon, lat), np.inf)
    order = reranked_order(np.where(agrees, verified[winner], verified), from_centre)
    tile_width = tiles[winner].shape[1]
    altitude = math.nan
    if focal_px:
        ground_per_tile_px = _tile_gsd(np.asarray(tile_corners_lonlat[winner]), tile_width)
        altitude = fit.scale * ground_per_tile_px * focal_px
    return Registration(True, winner, lon, lat, fit.rotation_deg, fit.scale, altitude,
                        fit.inliers, fit.matches, fit.inliers / fit.matches, "", verified,
                        tuple(int(i) for i in order))


def _tile_gsd(corners_lonlat: np.ndarray, tile_width: int) -> float:
    """Ground metres per tile pixel along the top edge."""
    (lon0, lat0), (lon1, lat1) = corners_lonlat[0], corners_lonlat[1]
    return float(haversine_m(lon0, lat0, lon1, lat1)) / tile_width


def reranked_order(verified_inliers, from_centre_m) -> np.ndarray:
    """Tiles (given in retrieval order) re-ranked by verified inliers, most first.

    Tiles that place the view where the winner does (within ``RegisterConfig.agree_m``) all
    verify that one position: the inliers between them only say how much of the view each
    covers (a neighbour's larger tile may cover more), so they tie at the winner's count and
    the one whose centre is nearest the position comes first (``from_centre_m``, inf for the
    other tiles). Remaining ties keep the retrieval order.
    """
    return np.lexsort((np.asarray(from_centre_m, np.float64), -np.asarray(verified_inliers)))


# --- from an index: views turned north-up at their working resolution ----------------------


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


def prepare_view(path, *, heading_deg: float, altitude_m: float, gsd_m: float,
                 tilt_deg: float = 0.0, tilt_azimuth_deg: float = 0.0,
                 working_gsd_m: float | None = None) -> PreparedView:
    """Read a UAV image, turn it north-up by its heading (the crop of
    :func:`g2cl.data.north_up`) and resize it to about ``working_gsd_m`` (never enlarged).

    ``gsd_m`` (ground metres per pixel of the file, as the index records) and ``altitude_m``
    give the focal length, hence the nadir pixel of a tilted view and the altitude estimate.
    """
    path = Path(path)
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
    turned = bool(np.isfinite(heading_deg))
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


def footprint_corners(geometry, tile_id: str, where) -> np.ndarray:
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

    def __init__(self, index, gallery, config: RegisterConfig, size: int = 2048):
        from geotiles.index import index_path

        self.index, self.gallery, self.config, self.size = index, gallery, config, size
        self.where = index_path(index.root)
        self._tiles: OrderedDict[int, tuple[np.ndarray, Features, np.ndarray, float]] = (
            OrderedDict())

    def get(self, row: int) -> tuple[np.ndarray, Features, np.ndarray, float]:
        """(pixels, features, footprint corners, ground metres per pixel) of gallery row."""
        if row not in self._tiles:
            tile = self.gallery.iloc[row]
            corners = footprint_corners(tile.geometry, tile["tile_id"], self.where)
            path = self.index.image_path(tile["location"])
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
            self._tiles[row] = (pixels, sift_features(pixels, self.config.max_features), corners,
                                float(gsd))
            if len(self._tiles) > self.size:
                self._tiles.popitem(last=False)
        self._tiles.move_to_end(row)
        return self._tiles[row]


VIEW_COLUMNS = ("image", "heading_deg", "altitude_m", "gsd_m", "tilt_deg", "tilt_azimuth_deg")
TIMING_COLUMNS = ("ms_view", "ms_view_features", "ms_tile_features", "ms_match")


def register_queries(views, tiles: TileCache, ranked: np.ndarray, *, progress: bool = False):
    """Register each view against the first ``config.k`` gallery rows of its ranking.

    ``views``: a table with :data:`VIEW_COLUMNS` (``image`` a path; NaN where unknown: no
    heading means the view is used as it is, no altitude or GSD means no scale prior);
    ``ranked``: (Q, D) gallery rows in retrieval order. Returns one row per view with the
    :class:`Registration` fields, the winning gallery row (``tile_row``, -1 for none), the
    re-ranked first k rows (``reranked_rows``) and the milliseconds of each stage.
    """
    import pandas as pd
    from tqdm import tqdm

    config = tiles.config
    records = []
    for view, rows in tqdm(zip(views.itertuples(index=False), np.asarray(ranked)),
                           total=len(views), disable=not progress, desc="registering"):
        rows = rows[: config.k]
        started = time.perf_counter()
        tile_gsds = [tiles.gallery.iloc[row].get("gsd_m", math.nan) for row in rows]
        finite = [g for g in tile_gsds if np.isfinite(g)]
        prepared = prepare_view(view.image, heading_deg=_number(view.heading_deg),
                                altitude_m=_number(view.altitude_m), gsd_m=_number(view.gsd_m),
                                tilt_deg=_number(view.tilt_deg),
                                tilt_azimuth_deg=_number(view.tilt_azimuth_deg),
                                working_gsd_m=min(finite) if finite else None)
        viewed = time.perf_counter()
        view_features = sift_features(prepared.image, config.max_features)
        featured = time.perf_counter()
        cached = [tiles.get(int(row)) for row in rows]
        tiled = time.perf_counter()
        expected = [prepared.gsd_m / gsd if np.isfinite(prepared.gsd_m) else None
                    for _, _, _, gsd in cached]
        try:
            result = register_view(
                prepared.image, prepared.point_px, [c[0] for c in cached],
                [c[2] for c in cached], expected_scales=expected, check_rotation=prepared.turned,
                focal_px=prepared.focal_px if np.isfinite(prepared.focal_px) else None,
                tile_features=[c[1] for c in cached], view_features=view_features,
                config=config)
        except InputError as exc:  # name the file whose view is at fault
            raise InputError(view.image, exc.problem) from None
        done = time.perf_counter()
        record = {name: getattr(result, name) for name in (
            "registered", "lon", "lat", "heading_correction_deg", "scale", "altitude_m",
            "inliers", "matches", "inlier_share", "failure")}
        record["tile_row"] = int(rows[result.tile]) if result.registered else -1
        record["reranked_rows"] = rows[list(result.reranked)]
        record.update(zip(TIMING_COLUMNS, np.array([viewed - started, featured - viewed,
                                                    tiled - featured, done - tiled]) * 1e3))
        records.append(record)
    return pd.DataFrame.from_records(records)


def _number(value) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


# --- evaluation: registered.csv and the `registered` block of metrics.json -------------------

REGISTERED_FILE = "registered.csv"
REGISTERED_WITHIN_M = (1, 2, 5, 10, 20, 50)
RERANKED_RECALL_KS = (1, 5)


def uav_views(index, view_ids) -> pd.DataFrame:
    """:data:`VIEW_COLUMNS` of UAV views of the index by tile_id, image paths made absolute."""
    import pandas as pd

    uav = index.uav().set_index("tile_id")
    rows = uav.loc[list(view_ids)]
    table = pd.DataFrame({"image": [index.image_path(p) for p in rows["location"]]})
    for column in VIEW_COLUMNS[1:]:
        table[column] = (rows[column].to_numpy(np.float64) if column in rows.columns
                         else np.full(len(rows), np.nan))
    return table


def photo_views(image_paths, headings) -> pd.DataFrame:
    """:data:`VIEW_COLUMNS` of image files: height above ground and GSD from their EXIF and
    DJI XMP where they have them (NaN otherwise), ``headings`` as given, nadir assumed."""
    import pandas as pd

    from geotiles.photos import read_pose

    rows = []
    for path, heading in zip(image_paths, headings):
        altitude = gsd = math.nan
        try:
            pose = read_pose(path)
        except InputError:  # no EXIF GPS: a simulated view or a screenshot
            pose = None
        if pose is not None and pose.ground_size_m() is not None:
            altitude = pose.height_above_ground_m
            gsd = pose.ground_size_m()[0] / pose.width_px
        rows.append({"image": Path(path), "heading_deg": heading, "altitude_m": altitude,
                     "gsd_m": gsd, "tilt_deg": 0.0, "tilt_azimuth_deg": 0.0})
    return pd.DataFrame(rows, columns=list(VIEW_COLUMNS))


def registered_table(queries, gallery, ranked_rows: np.ndarray, registrations,
                     recall_depth: int) -> pd.DataFrame:
    """One row per query of registered.csv: truth, the estimate and where it came from
    (``source``: 'registered', or 'retrieval top-1' when nothing registered), the fit, the
    re-ranked locations (the first ``recall_depth``) and the stage timings.

    ``queries``: query_id, location_id, lon, lat (truth); ``ranked_rows``: (Q, D) gallery rows
    in retrieval order; ``registrations``: :func:`register_queries`' table.
    """
    import pandas as pd

    from .metrics import localisation_errors

    queries = queries.reset_index(drop=True)
    gallery = gallery.reset_index(drop=True)
    ranked_rows = np.asarray(ranked_rows)
    top1 = gallery.iloc[ranked_rows[:, 0]]
    registered = registrations["registered"].to_numpy(bool)
    lon = np.where(registered, registrations["lon"], top1["lon"])
    lat = np.where(registered, registrations["lat"], top1["lat"])
    truth = queries[["lon", "lat"]].to_numpy(np.float64)
    winner = registrations["tile_row"].to_numpy()
    table = pd.DataFrame({
        "query_id": queries["query_id"],
        "location_id": queries["location_id"],
        "true_lon": truth[:, 0],
        "true_lat": truth[:, 1],
        "registered": registered,
        "source": np.where(registered, "registered", "retrieval top-1"),
        "lon": lon,
        "lat": lat,
        "error_m": localisation_errors(np.column_stack([lon, lat]), truth),
        "top1_error_m": localisation_errors(top1[["lon", "lat"]].to_numpy(np.float64), truth),
        "tile_id": np.where(registered, gallery["tile_id"].to_numpy()[winner], ""),
        "tile_location_id": np.where(registered, gallery["location_id"].to_numpy()[winner], ""),
    })
    for column in ("inliers", "matches", "inlier_share", "heading_correction_deg", "scale"):
        table[column] = registrations[column].to_numpy()
    table["altitude_estimate_m"] = registrations["altitude_m"].to_numpy()
    table["failure"] = registrations["failure"].to_numpy()
    locations = gallery["location_id"].to_numpy()
    for position in range(recall_depth):
        table[f"reranked_location_{position + 1}"] = [
            locations[_reranked(head, rows)[position]] if position < len(rows) else ""
            for head, rows in zip(registrations["reranked_rows"], ranked_rows)]
    for column in TIMING_COLUMNS:
        table[column] = registrations[column].to_numpy()
    return table


def _reranked(head: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """A whole ranking whose first len(head) rows are replaced by their re-ranked order."""
    return np.concatenate([np.asarray(head), rows[len(head):]])


def registered_metrics(table, *, k: int, matcher: str) -> dict:
    """The `registered` block of metrics.json from registered.csv's table alone."""
    from .metrics import error_summary

    registered = table["registered"].to_numpy(bool)
    truth = table["location_id"].to_numpy()
    ranked = table[[f"reranked_location_{n}" for n in range(1, max(RERANKED_RECALL_KS) + 1)]]
    ranked = ranked.to_numpy()
    block = {
        "k": k,
        "matcher": matcher,
        "queries": len(table),
        "registration_rate": float(registered.mean()),
        "estimate": "the registered position where a tile registered, else the retrieval "
                    "top-1 tile centre (registered.csv's `source` says which)",
        "localisation": error_summary(table["error_m"], REGISTERED_WITHIN_M),
        "localisation_registered_only": (error_summary(table.loc[registered, "error_m"],
                                                       REGISTERED_WITHIN_M)
                                         if registered.any() else None),
        "retrieval_top1_localisation": error_summary(table["top1_error_m"], REGISTERED_WITHIN_M),
        "median_ms": {column: float(table[column].median()) for column in TIMING_COLUMNS},
    }
    for n in RERANKED_RECALL_KS:
        block[f"reranked_recall@{n}"] = float((ranked[:, :n] == truth[:, None]).any(axis=1).mean())
    return block


def registered_layer(table):
    """results.gpkg's `registered` layer: each query's final estimate as a point, with the
    source that gave it."""
    import geopandas as gpd

    from geotiles.index import CRS

    columns = ["query_id", "location_id", "source", "error_m", "top1_error_m", "tile_id",
               "inliers", "inlier_share", "heading_correction_deg", "scale",
               "altitude_estimate_m"]
    return gpd.GeoDataFrame(table[columns].reset_index(drop=True),
                            geometry=gpd.points_from_xy(table["lon"], table["lat"]), crs=CRS)
