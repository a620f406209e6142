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
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from geotiles.geodesy import haversine_m
from geotiles.geodesy import to_local as local_transformer

if TYPE_CHECKING:  # for annotations; the functions that use pandas import it themselves
    from collections.abc import Callable, Sequence

    from numpy.typing import ArrayLike
from .features import Features, hull_share, mutual_ratio_matches, sift_features
from .heading import wrap_deg
from .settings import RegisterConfig

if TYPE_CHECKING:
    from .matchers import Matcher

# Anything smaller than this (after turning north-up and resizing) has too few SIFT octaves to
# give a trustworthy fit.
MIN_VIEW_PX = 32


def size_failure(view: np.ndarray) -> str:
    """Why ``view`` (H x W x channels) is too small to register, or '' when it is not: one
    such frame is not registered, as one without a plausible fit is not."""
    height, width = view.shape[:2]
    if min(width, height) >= MIN_VIEW_PX:
        return ""
    return f"view of {width}x{height} px is too small to register (at least {MIN_VIEW_PX} px a side)"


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
               expected_scale: float | None, check_rotation: bool | Callable[[float], bool],
               config: RegisterConfig, matcher: Matcher | None = None,
               north_deg: float = 0.0) -> TileMatch:
    """Fit and judge the similarity taking ``view`` onto ``tile``.

    ``view_size``: (width, height) of the view; ``expected_scale``: tile pixels per view pixel
    that the altitude prior predicts (None: no prior, any scale from 1/8 to 8 is accepted);
    ``check_rotation``: whether the view was turned north-up by a known heading (its fit may
    then turn it at most ``config.max_rotation_deg``), or which rotations its heading prior
    allows (:meth:`g2cl.position.heading.HeadingPriors.allows`). ``matcher``: the feature
    matcher (:mod:`g2cl.position.matchers`; SIFT's mutual ratio test by default);
    ``north_deg``: where north points in the tile (a map window's grid convergence), which the
    fitted rotation is measured from.
    """
    pairs = (mutual_ratio_matches(view.descriptors, tile.descriptors, config.ratio)
             if matcher is None else matcher.pairs(view, tile))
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
    if north_deg:
        rotation = float(wrap_deg(rotation - north_deg))
    spread = hull_share(source[inliers], *view_size)
    low, high = (1 / 8, 8.0) if expected_scale is None else (
        expected_scale * (1 - config.scale_tolerance), expected_scale * (1 + config.scale_tolerance))
    failure = ""
    if inliers.sum() < config.min_inliers:
        failure = f"{int(inliers.sum())} inliers, fewer than {config.min_inliers}"
    elif not low <= scale <= high:
        failure = f"scale {scale:.3f} outside the altitude prior [{low:.3f}, {high:.3f}]"
    elif not _rotation_allowed(rotation, check_rotation, config.max_rotation_deg):
        failure = f"rotation {rotation:.1f} deg beyond the heading uncertainty"
    elif spread < config.min_spread:
        failure = f"inliers cover {spread:.1%} of the view, packed in one place"
    return TileMatch(len(pairs), int(inliers.sum()), scale, rotation, spread, matrix, failure)


def _rotation_allowed(rotation: float, check: bool | Callable[[float], bool],
                      max_rotation_deg: float) -> bool:
    if callable(check):
        return bool(check(rotation))
    return not check or abs(rotation) <= max_rotation_deg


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
    gsd_m: float = math.nan  # ground metres per pixel of the winning target


@dataclass(frozen=True, eq=False)
class Target:
    """What a view is registered against: a gallery tile (:func:`tile_target`) or a window of
    the map (:mod:`g2cl.position.map_windows`). ``lonlat`` places one of its pixels on the
    ground; ``gsd_m``: ground metres per pixel; ``north_deg``: where north points in it
    (clockwise from up); ``window``: the map window, for the dense matcher."""

    pixels: np.ndarray
    features: Features | None
    lonlat: Callable[[np.ndarray], tuple[float, float]]
    centre: tuple[float, float]
    gsd_m: float
    north_deg: float = 0.0
    window: object = None


def tile_target(pixels: np.ndarray, corners_lonlat: ArrayLike,
                features: Features | None = None) -> Target:
    """A gallery tile as a target, placed by its footprint corners (:func:`tile_point_lonlat`)."""
    corners = np.asarray(corners_lonlat, np.float64)[:4]
    size = (pixels.shape[1], pixels.shape[0])
    return Target(pixels, features, lambda point: tile_point_lonlat(corners, size, point),
                  tuple(corners.mean(axis=0)), _tile_gsd(corners, pixels.shape[1]))


def register_view(view: np.ndarray, point_px: ArrayLike, tiles: list[np.ndarray],
                  tile_corners_lonlat: Sequence[ArrayLike], *,
                  expected_scales: Sequence[float | None] | None = None,
                  check_rotation: bool | Callable[[float], bool] = True,
                  focal_px: float | None = None, tile_features: list[Features] | None = None,
                  config: RegisterConfig = RegisterConfig(),
                  view_features: Features | None = None,
                  matcher: Matcher | None = None) -> Registration:
    """Register a north-up ``view`` (H x W x 3 uint8) against ``tiles`` (north-up images) and
    place its pixel ``point_px`` (e.g. the camera's nadir) on the ground.

    ``tile_corners_lonlat``: per tile, its footprint corners (see :func:`tile_point_lonlat`);
    ``expected_scales``: per tile, the tile pixels per view pixel the altitude prior predicts
    (None entries or None: no prior); ``focal_px``: the view's focal length in its own pixels,
    which turns the fitted scale into an altitude (nadir view over flat ground).
    ``tile_features`` / ``view_features``: precomputed features (a gallery's may be cached);
    ``matcher``: the feature matcher (:mod:`g2cl.position.matchers`; SIFT by default).
    """
    features = tile_features or [None] * len(tiles)
    targets = [tile_target(tile, corners, found)
               for tile, corners, found in zip(tiles, tile_corners_lonlat, features)]
    return register_targets(view, point_px, targets, expected_scales=expected_scales,
                            check_rotation=check_rotation, focal_px=focal_px, config=config,
                            view_features=view_features, matcher=matcher)


def register_targets(view: np.ndarray, point_px: ArrayLike, targets: list[Target], *,
                     expected_scales: Sequence[float | None] | None = None,
                     check_rotation: bool | Callable[[float], bool] = True,
                     focal_px: float | None = None, config: RegisterConfig = RegisterConfig(),
                     view_features: Features | None = None,
                     matcher: Matcher | None = None) -> Registration:
    """:func:`register_view` against any :class:`Target`, with a feature ``matcher``
    (:mod:`g2cl.position.matchers`; SIFT by default)."""
    height, width = view.shape[:2]
    too_small = size_failure(view)
    if too_small:
        return Registration(False, -1, math.nan, math.nan, math.nan, math.nan, math.nan, 0, 0,
                            math.nan, too_small, (0,) * len(targets), tuple(range(len(targets))))
    extract = ((lambda image: sift_features(image, config.max_features)) if matcher is None
               else matcher.features)
    if view_features is None:
        view_features = extract(view)
    if expected_scales is None:
        expected_scales = [None] * len(targets)
    fits, shared = [], {}
    for target, expected in zip(targets, expected_scales):
        # Targets that share one features object (neighbours in one map window) share its fit.
        key = None if target.features is None else (id(target.features), expected,
                                                    target.north_deg)
        fit = shared.get(key)
        if fit is None:
            fit = match_tile(view_features, (width, height),
                             target.features if key else extract(target.pixels),
                             expected_scale=expected, check_rotation=check_rotation,
                             config=config, matcher=matcher, north_deg=target.north_deg)
            if key:
                shared[key] = fit
        fits.append(fit)
    return decide(fits, targets, point_px, focal_px=focal_px, config=config)


def decide(fits: list[TileMatch], targets: list[Target], point_px: ArrayLike, *,
           focal_px: float | None, config: RegisterConfig) -> Registration:
    """The registration the fits of one view against ``targets`` give: the plausible fit with
    the most verified inliers wins (retrieval order breaks ties), and the targets re-ranked."""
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
    fixes = [target.lonlat(fit.matrix @ point) if fit.plausible else (math.nan, math.nan)
             for fit, target in zip(fits, targets)]
    winner = int(np.argmax(verified))  # first of the best: retrieval order breaks ties
    fit = fits[winner]
    lon, lat = fixes[winner]
    agrees = haversine_m(*np.array(fixes).T, lon, lat) <= config.agree_m
    centres = np.array([target.centre for target in targets])
    from_centre = np.where(agrees, haversine_m(centres[:, 0], centres[:, 1], lon, lat), np.inf)
    order = reranked_order(np.where(agrees, verified[winner], verified), from_centre)
    altitude = fit.scale * targets[winner].gsd_m * focal_px if focal_px else math.nan
    return Registration(True, winner, lon, lat, fit.rotation_deg, fit.scale, altitude,
                        fit.inliers, fit.matches, fit.inliers / fit.matches, "", verified,
                        tuple(int(i) for i in order), targets[winner].gsd_m)


def _tile_gsd(corners_lonlat: np.ndarray, tile_width: int) -> float:
    """Ground metres per tile pixel along the top edge."""
    (lon0, lat0), (lon1, lat1) = corners_lonlat[0], corners_lonlat[1]
    return float(haversine_m(lon0, lat0, lon1, lat1)) / tile_width


def reranked_order(verified_inliers: ArrayLike, from_centre_m: ArrayLike) -> np.ndarray:
    """Tiles (given in retrieval order) re-ranked by verified inliers, most first.

    Tiles that place the view where the winner does (within ``RegisterConfig.agree_m``) all
    verify that one position: the inliers between them only say how much of the view each
    covers (a neighbour's larger tile may cover more), so they tie at the winner's count and
    the one whose centre is nearest the position comes first (``from_centre_m``, inf for the
    other tiles). Remaining ties keep the retrieval order.
    """
    return np.lexsort((np.asarray(from_centre_m, np.float64), -np.asarray(verified_inliers)))
