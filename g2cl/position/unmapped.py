"""States over ground the map lacks: the holes in its grid of locations and a margin past its
edge, so that a flight may cross them.

The filter's states are the map's locations. A UAV over a hole in the map (nodata, an area never
mapped) or past its edge is at none of them: with locations alone, the posterior has nowhere to
go but the nearest mapped cell, where it stays concentrated (a confident wrong position) and
from where it cannot cross a hole wider than the transition's reach (the fixes after it are
then rejected as impossible). So the grid also holds *unmapped* states: the points of a square
lattice of the grid's spacing over the locations' bounding box, widened by ``margin_spacings``
spacings, that lie farther than :data:`GAP_SPACINGS` spacings from every location. Their
emission is the mean emission of the mapped states: the map says nothing for or against them.
A posterior that spreads over them says "somewhere the map does not show", and the track's
stage there is ``none`` unless a fix places the frame.

A map of several parts far apart (islands, or the regions of a merged index a continent apart)
gets a lattice per part, each over its own bounding box in its own local frame: one box over
all of them would be mostly ocean, and past a few regions more points than memory holds. Parts
are the groups of locations linked by gaps shorter than twice the margin plus two spacings, so
two parts never have overlapping margins.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from geotiles.geodesy import EARTH_RADIUS_M, local_metres, to_local, unit_vectors

GAP_SPACINGS = 0.75


def map_parts(lon: np.ndarray, lat: np.ndarray, link_m: float) -> np.ndarray:
    """A part number per location: locations closer than ``link_m`` share a part, and so do
    the locations linked to them."""
    xyz = unit_vectors(lon, lat)
    pairs = cKDTree(xyz).query_pairs(2 * np.sin(link_m / (2 * EARTH_RADIUS_M)), output_type="ndarray")
    links = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(xyz),) * 2)
    return connected_components(links, directed=False)[1]


def unmapped_points(lon: np.ndarray, lat: np.ndarray, spacing_m: float,
                    margin_spacings: float) -> tuple[np.ndarray, np.ndarray]:
    """(lon, lat) of the unmapped states of a map whose locations are (``lon``, ``lat``),
    ``spacing_m`` apart (module notes)."""
    lon, lat = np.asarray(lon, np.float64), np.asarray(lat, np.float64)
    parts = map_parts(lon, lat, (2 * margin_spacings + 2) * spacing_m)
    found = [_part_points(lon[parts == part], lat[parts == part], spacing_m, margin_spacings)
             for part in np.unique(parts)]
    return (np.concatenate([f[0] for f in found]), np.concatenate([f[1] for f in found]))


def _part_points(lon: np.ndarray, lat: np.ndarray, spacing_m: float,
                 margin_spacings: float) -> tuple[np.ndarray, np.ndarray]:
    origin = (float(np.mean(lon)), float(np.mean(lat)))
    xy = local_metres(np.column_stack([lon, lat]), origin)
    low = xy.min(axis=0) - margin_spacings * spacing_m
    high = xy.max(axis=0) + margin_spacings * spacing_m
    east = np.arange(low[0], high[0] + 1e-9, spacing_m)
    north = np.arange(low[1], high[1] + 1e-9, spacing_m)
    lattice = np.stack(np.meshgrid(east, north), axis=-1).reshape(-1, 2)
    distance, _ = cKDTree(xy).query(lattice)
    gaps = lattice[distance > GAP_SPACINGS * spacing_m]
    if not len(gaps):
        return np.empty(0), np.empty(0)
    back_lon, back_lat = to_local(*origin).transform(gaps[:, 0], gaps[:, 1], direction="INVERSE")
    return np.asarray(back_lon, np.float64), np.asarray(back_lat, np.float64)


def with_unmapped(likelihoods: np.ndarray, unmapped: int) -> np.ndarray:
    """(F, N + ``unmapped``): each frame's emission at the N mapped states, then at the
    unmapped ones their mean, which keeps every row's scale."""
    likelihoods = np.asarray(likelihoods, np.float64)
    level = likelihoods.mean(axis=1, keepdims=True)
    return np.concatenate([likelihoods, np.repeat(level, unmapped, axis=1)], axis=1)
