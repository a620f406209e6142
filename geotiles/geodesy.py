"""Distances on a spherical Earth, shared by every tool that measures metres between positions.

One sphere for the whole project, so that a neighbour distance, a localisation error and a
simulated jitter are all in the same metres; and one local ground frame (:func:`local_crs`),
metres east and north of a point, for the simulated cameras, registration and plots. (The
location grid has a projection of its own for a whole region: :mod:`geotiles.grid`.)
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike
from pyproj import CRS, Geod, Transformer

# IUGG mean Earth radius R1 = (2a + b) / 3 of the WGS84 ellipsoid: the sphere whose great-circle
# distances are closest on average to the ellipsoid's (errors stay within about 0.5 %).
EARTH_RADIUS_M = 6_371_008.8


def haversine_m(lon1: ArrayLike, lat1: ArrayLike, lon2: ArrayLike, lat2: ArrayLike) -> np.ndarray:
    """Great-circle distance in metres between (lon1, lat1) and (lon2, lat2), in degrees.

    Broadcasts like numpy. The atan2 form keeps full relative precision for points centimetres
    apart (where an arccos of the dot product would round to zero) and never produces NaN when
    rounding pushes the haversine term a hair above 1 for antipodal points.
    """
    lon1, lat1, lon2, lat2 = (
        np.radians(np.asarray(v, dtype=np.float64)) for v in (lon1, lat1, lon2, lat2)
    )
    half_chord_sq = (
        np.sin((lat2 - lat1) / 2) ** 2
        + np.cos(lat1) * np.cos(lat2) * np.sin((lon2 - lon1) / 2) ** 2
    )
    half_chord_sq = np.clip(half_chord_sq, 0.0, 1.0)
    central_angle = 2 * np.arctan2(np.sqrt(half_chord_sq), np.sqrt(1 - half_chord_sq))
    return EARTH_RADIUS_M * central_angle


def local_crs(lon0: float, lat0: float) -> CRS:
    """Metres east and north of (lon0, lat0) on the ground: the azimuthal equidistant
    projection on WGS84 centred there, whose distances and bearings from the centre are exact
    (a camera's footprint around its nadir point, a tile around its centre)."""
    return CRS.from_proj4(f"+proj=aeqd +lat_0={float(lat0)!r} +lon_0={float(lon0)!r} +datum=WGS84 +units=m +no_defs")


@lru_cache(maxsize=4096)
def to_local(lon0: float, lat0: float) -> Transformer:
    """lon/lat (WGS84, always x first) to :func:`local_crs` of (lon0, lat0); one per centre and
    process, since building a transformer takes milliseconds."""
    return Transformer.from_crs("EPSG:4326", local_crs(lon0, lat0), always_xy=True)


_GEOD = Geod(ellps="WGS84")


def from_local(lon0: float, lat0: float, east: ArrayLike, north: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """lon/lat of points ``east`` and ``north`` metres of (lon0, lat0) in :func:`local_crs`,
    from the geodesic at their bearing and distance from the centre (which that projection
    keeps exact), without building a transformer: microseconds rather than milliseconds."""
    east, north = np.broadcast_arrays(np.asarray(east, np.float64), np.asarray(north, np.float64))
    lons, lats, _ = _GEOD.fwd(np.full(east.shape, float(lon0)), np.full(east.shape, float(lat0)),
                              np.degrees(np.arctan2(east, north)), np.hypot(east, north))
    return np.asarray(lons, np.float64), np.asarray(lats, np.float64)


def local_metres(lonlat: ArrayLike, origin: tuple[float, float]) -> np.ndarray:
    """(N, 2) metres east and north of ``origin`` (lon, lat) of the (N, 2) lon/lat points."""
    lonlat = np.asarray(lonlat, dtype=np.float64).reshape(-1, 2)
    east, north = to_local(float(origin[0]), float(origin[1])).transform(lonlat[:, 0], lonlat[:, 1])
    return np.column_stack([east, north])


def unit_vectors(lon: ArrayLike, lat: ArrayLike) -> np.ndarray:
    """Points on the unit sphere (N, 3) for lon/lat in degrees.

    Euclidean (chord) distance between these vectors is 2 sin(angle / 2), which increases
    strictly with the great-circle angle, so any Euclidean nearest-neighbour search over them
    returns exact great-circle neighbours, with no special case at the poles or the antimeridian.
    """
    lon = np.radians(np.asarray(lon, dtype=np.float64))
    lat = np.radians(np.asarray(lat, dtype=np.float64))
    cos_lat = np.cos(lat)
    return np.stack([cos_lat * np.cos(lon), cos_lat * np.sin(lon), np.sin(lat)], axis=-1)


def grid_spacing_m(lon: ArrayLike, lat: ArrayLike) -> float:
    """Median distance from a location to its nearest other one: the grid's spacing."""
    if len(lon) < 2:
        raise ValueError("a grid spacing needs at least two locations")
    from scipy.spatial import cKDTree

    tree = cKDTree(unit_vectors(lon, lat))
    chord, _ = tree.query(tree.data, k=2)
    return float(np.median(2 * EARTH_RADIUS_M * np.arcsin(chord[:, 1] / 2)))
