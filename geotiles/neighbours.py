"""Exact k-nearest-neighbour sets by great-circle distance: the geographic neighbourhoods Phi_i.

The search runs in a KD-tree over 3-D unit vectors. Chord length grows strictly with the
great-circle angle, so the tree's Euclidean order is the haversine order everywhere on the
sphere: no projection, no special case at the poles or across the antimeridian, and
O(n log n) instead of the all-pairs matrix.
"""

from __future__ import annotations

import os

import numpy as np
import pandas as pd
import pyarrow as pa
from numpy.typing import ArrayLike
from scipy.spatial import cKDTree

from .errors import InputError
from .geodesy import EARTH_RADIUS_M, haversine_m, unit_vectors
from .index import Index, index_path, large_strings, neighbour_sets, read_locations, update_index
from .outputs import holds_lock

# Points per block of the distance computation: temporaries of a few MB at k = 16.
BLOCK = 16_384


def _invalid_positions(lon: np.ndarray, lat: np.ndarray) -> np.ndarray:
    return np.flatnonzero(~(np.isfinite(lon) & np.isfinite(lat) & (np.abs(lat) <= 90)))


def _check_unique_ids(ids: pd.Index, source) -> None:
    duplicated = ids.duplicated()
    if duplicated.any():
        raise InputError(source, f"location_id {ids[duplicated][0]!r} occurs more than once")


def nearest_neighbours(lon: ArrayLike, lat: ArrayLike, k: int, workers: int = -1) -> tuple[np.ndarray, np.ndarray]:
    """The k nearest other points of every point, by great-circle distance.

    Returns ``(neighbour_index (n, k) int64, distance_m (n, k) float64)``, each row sorted by
    increasing haversine distance. Raises ``ValueError`` when there are fewer than k + 1
    points (some point would have fewer than k others) or a coordinate is not a position.
    """
    lon = np.asarray(lon, dtype=np.float64)
    lat = np.asarray(lat, dtype=np.float64)
    count = len(lon)
    if k < 1:
        raise ValueError(f"k must be at least 1, not {k}")
    if count < k + 1:
        raise ValueError(f"{count} points cannot give each of them {k} neighbours "
                         f"(needs at least {k + 1})")
    invalid = _invalid_positions(lon, lat)
    if invalid.size:
        first = invalid[0]
        raise ValueError(f"point {first} (lon {lon[first]}, lat {lat[first]}) is not a position")

    vectors = unit_vectors(lon, lat)
    _, found = cKDTree(vectors).query(vectors, k=k + 1, workers=workers)
    # The point itself is dropped by identity, not by position. It is almost always first, but
    # among exact duplicates every chord is 0 and the tree may list a twin first, or (with more
    # than k twins) leave the point out altogether, in which case the last result, also at
    # distance 0, is the spare.
    neighbour_index = found[:, 1:].astype(np.int64)
    twinned = np.flatnonzero(found[:, 0] != np.arange(count))
    if twinned.size:
        is_self = found[twinned] == twinned[:, None]
        is_self[~is_self.any(axis=1), k] = True
        neighbour_index[twinned] = found[twinned][~is_self].reshape(len(twinned), k)

    # Reported distances are haversine, not the chord's angle, so they equal haversine_m to the
    # last bit. Blocks of points keep the temporaries in cache (about twice as fast at 1M).
    # Chord and haversine can round differently for near-ties; ordering by the distance we
    # report keeps every row non-decreasing.
    distance_m = np.empty(neighbour_index.shape)
    for start in range(0, count, BLOCK):
        rows = slice(start, start + BLOCK)
        block = neighbour_index[rows]
        distance = haversine_m(lon[rows, None], lat[rows, None], lon[block], lat[block])
        order = np.argsort(distance, axis=1, kind="stable")
        neighbour_index[rows] = np.take_along_axis(block, order, axis=1)
        distance_m[rows] = np.take_along_axis(distance, order, axis=1)
    return neighbour_index, distance_m


def _checked_neighbours(locations: pd.DataFrame, k: int, source, workers: int):
    """(location ids, neighbour rows (n, k), distances (n, k)) of validated locations."""
    ids = locations["location_id"].to_numpy()
    lon = locations["lon"].to_numpy(dtype=np.float64)
    lat = locations["lat"].to_numpy(dtype=np.float64)
    if len(ids) < k + 1:
        raise InputError(source, f"has {len(ids)} location(s); k={k} needs at least {k + 1}")
    _check_unique_ids(pd.Index(ids), source)
    invalid = _invalid_positions(lon, lat)
    if invalid.size:
        first = invalid[0]
        raise InputError(source, f"location {ids[first]!r} has no valid position "
                                 f"(lon {lon[first]}, lat {lat[first]})")
    names = large_strings(locations["location_id"])
    return (names, *nearest_neighbours(lon, lat, k, workers=workers))


def neighbour_table(
    locations: pd.DataFrame, k: int, source: str | os.PathLike | None = None, workers: int = -1
) -> pd.DataFrame:
    """The ``neighbours`` layer for ``locations`` (columns location_id, lon, lat): one row per
    neighbour (location_id, rank, neighbour_id, distance_m).

    ``source`` names the index in errors. Too few locations is an error rather than a quietly
    smaller k: the trainer sizes its tensors by k and should not get a different one than asked.
    """
    names, neighbour_index, distance_m = _checked_neighbours(locations, k, source, workers)
    # Arrow gathers the ids without making millions of Python strings.
    return pa.table({
        "location_id": names.take(pa.array(np.repeat(np.arange(len(names)), k))),
        "rank": np.tile(np.arange(1, k + 1, dtype=np.int64), len(names)),
        "neighbour_id": names.take(pa.array(neighbour_index.ravel())),
        "distance_m": distance_m.ravel(),
    }).to_pandas()


@holds_lock("directory")
def compute_neighbours(directory: str | os.PathLike, k: int, workers: int = -1) -> pd.DataFrame:
    """Compute the neighbour sets of an index's locations and store them in that index.

    Returns them as stored: one row per location, ``location_id``, ``neighbour_id_1..k``,
    ``distance_m_1..k`` (``read_index`` gives the one-row-per-neighbour table).
    """
    names, neighbour_index, distance_m = _checked_neighbours(
        read_locations(directory), k, index_path(directory), workers)
    sets = neighbour_sets(names, names, neighbour_index, distance_m)
    update_index(directory, neighbours=sets,
                 meta={"neighbours_k": k, "neighbours_earth_radius_m": EARTH_RADIUS_M})
    return sets.to_pandas()


def neighbour_tensors(index: Index) -> tuple[np.ndarray, np.ndarray]:
    """``(neighbour_index (L, K) int64, neighbour_distance_m (L, K) float64)`` of an index.

    Rows follow ``index.locations`` and neighbour_index holds row positions in it, which is
    what a trainer needs; whatever order the table was stored in does not matter.
    """
    source = index_path(index.root)
    table = index.neighbours
    if table is None or table.empty:
        raise InputError(source, "has no neighbours (run `geotiles neighbours` first)")
    location_ids = pd.Index(index.locations["location_id"])
    _check_unique_ids(location_ids, source)
    row = location_ids.get_indexer(table["location_id"])
    neighbour = location_ids.get_indexer(table["neighbour_id"])
    if (row < 0).any() or (neighbour < 0).any():
        raise InputError(source, "neighbours name locations the index no longer has "
                                 "(stale: rerun `geotiles neighbours`)")
    count = len(location_ids)
    k = int(table["rank"].max())
    rank = table["rank"].to_numpy(dtype=np.int64)
    cell = row * k + rank - 1
    if len(table) != count * k or rank.min() < 1 or np.unique(cell).size != count * k:
        raise InputError(source, f"neighbours do not give every location ranks 1..{k} exactly "
                                 "once (rerun `geotiles neighbours`)")
    neighbour_index = np.empty(count * k, dtype=np.int64)
    neighbour_distance_m = np.empty(count * k, dtype=np.float64)
    neighbour_index[cell] = neighbour
    neighbour_distance_m[cell] = table["distance_m"].to_numpy(dtype=np.float64)
    return neighbour_index.reshape(count, k), neighbour_distance_m.reshape(count, k)
