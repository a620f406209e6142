"""The dataset index: one GeoPackage per dataset directory, the only contract between tools.

Layers (all geometries in WGS84, EPSG:4326):
- ``locations``: points; ``location_id`` (str), ``lon``, ``lat``, ``split`` ('' until assigned).
- ``tiles``: footprint polygons; ``tile_id``, ``location_id``, ``platform`` ('satellite'|'uav'),
  ``scale``, ``epoch``, ``altitude_m``, ``heading_deg``, ``gsd_m``, ``lon``/``lat`` (the image
  centre, which for a jittered or real UAV view differs from the location centre),
  ``nodata_fraction``, ``location`` (image path relative to the directory: GDAL's GTI name) and,
  for the frames of a flight, ``sequence_id``, ``frame`` (0, 1, ... in flight order) and
  ``time_s`` (seconds since the flight's first frame); '' / null for every other tile, and
  filled in so when an older index lacks them.
- ``neighbours``: ``location_id``, ``rank`` (1..K), ``neighbour_id``, ``distance_m``, one row per
  neighbour. Stored as ``neighbour_sets``, one row per location (``location_id``,
  ``neighbour_id_1..K``, ``distance_m_1..K``, null where a location has fewer), with
  ``neighbours`` a view of it in the long form: GDAL, geopandas and QGIS read either. SQLite's
  cost is per row, so K times fewer rows write about 5x faster (benchmarks/results/index.md).
  Indexes written before read as they are (a plain ``neighbours`` table).
- ``metadata``: table of ``key``/``value`` (JSON) pairs: how the dataset was made.

Every write goes to a temporary file that replaces the index in one rename, so a reader never
sees half an index and an interrupted command leaves the previous index intact.

An index of at least :data:`PARQUET_MIN_ROWS` locations and tiles also gets a GeoParquet copy
of ``locations`` and ``tiles`` in ``index.parquet/``, which readers use where it matches the
GeoPackage (:mod:`geotiles.index_parquet`). ``neighbour_sets`` has none: a copy cost an update
more (3.5 s at 1M) than it saved a read (0.9 s), and the update is the command a user waits on.
"""

from __future__ import annotations

import json
import os
import shutil
import sqlite3
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import geopandas as gpd
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyogrio

from .errors import InputError
from .index_parquet import (COPIED, COPY_KEY, arrow_layer, matching_copies, read_copy, remove_stale,
                            staged_copies)
from .outputs import atomic_file, locked

# With Arrow's default allocator (mimalloc), the same read of a 1M-location index's neighbours
# took 34 s instead of 3.8 s with the system allocator, on this project's virtual machines, and
# an Arrow gather swung from 0.2 to 6 s between runs while the system allocator's stayed at
# 0.25 s (benchmarks/results/index.md; why was not measured). A choice made in the environment
# (ARROW_DEFAULT_MEMORY_POOL) is kept. pandas 3 keeps its strings in Arrow, so this is the
# allocator of every string column of the process, not only the index's.
if "ARROW_DEFAULT_MEMORY_POOL" not in os.environ:
    pa.set_memory_pool(pa.system_memory_pool())

INDEX_FILE = "index.gpkg"
# Metadata key: folders outside the dataset that hold its images (a DenseUAV tree, photos).
IMAGE_ROOTS = "image_roots"
CRS = "EPSG:4326"

LOCATION_COLUMNS = {"location_id": str, "lon": float, "lat": float, "split": str}
TILE_COLUMNS = {
    "tile_id": str,
    "location_id": str,
    "platform": str,
    "scale": "Int64",
    "epoch": str,
    "altitude_m": float,
    "heading_deg": float,
    "gsd_m": float,
    "lon": float,
    "lat": float,
    "nodata_fraction": float,
    "location": str,
    "sequence_id": str,
    "frame": "Int64",
    "time_s": float,
}
NEIGHBOUR_COLUMNS = {"location_id": str, "rank": int, "neighbour_id": str, "distance_m": float}
NEIGHBOURS, NEIGHBOUR_SETS = "neighbours", "neighbour_sets"
# Locations + tiles from which write_index adds the Parquet copy by default. Below it the copy
# would cost more than it saves: a read from the GeoPackage takes well under a second, and the
# tests' and the sample's indexes (thousands of rows) stay as they were.
PARQUET_MIN_ROWS = 100_000


@dataclass
class Index:
    """An index read into memory. ``root`` is the directory that image paths are relative to."""

    root: Path
    locations: gpd.GeoDataFrame  # plain DataFrames when read with geometry=False
    tiles: gpd.GeoDataFrame
    neighbours: pd.DataFrame | None = None
    meta: dict = field(default_factory=dict)

    def image_path(self, relative: str) -> Path:
        """The image file of a tile, which must lie in the dataset folder or in one of the
        image folders recorded when the index was built: an index is data, and a crafted
        ``location`` such as ``../../../etc/passwd`` must not make the tools open other files."""
        path = (self.root / relative).resolve()
        allowed = [self.root, *(Path(p).resolve() for p in self.meta.get(IMAGE_ROOTS, []))]
        if not any(path == root or root in path.parents for root in allowed):
            raise InputError(index_path(self.root), f"tile image {relative!r} lies outside the "
                                                    "dataset folder and its recorded image folders")
        return path

    def satellite(self) -> gpd.GeoDataFrame:
        return self.tiles[self.tiles["platform"] == "satellite"]

    def uav(self) -> gpd.GeoDataFrame:
        return self.tiles[self.tiles["platform"] == "uav"]


def index_path(directory: str | os.PathLike) -> Path:
    return Path(directory) / INDEX_FILE


def _conform(frame: pd.DataFrame, columns: dict) -> pd.DataFrame:
    """Add missing optional columns, order and type them, so every writer yields one schema.
    The caller's frame is left as it was: pandas 3 copies a column on write (copy-on-write),
    so no deep copy of millions of rows is needed to protect it."""
    frame = frame.copy(deep=False)
    for name, kind in columns.items():
        if name not in frame.columns:
            frame[name] = pd.NA if kind == "Int64" else (np.nan if kind is float else "")
    for name, kind in columns.items():
        if kind is str:
            frame[name] = frame[name].fillna("").astype(str)
        else:
            frame[name] = frame[name].astype(kind)
    extra = [c for c in frame.columns if c not in columns and c != "geometry"]
    ordered = list(columns) + extra + (["geometry"] if "geometry" in frame.columns else [])
    return frame[ordered]


def make_locations(location_ids, lon, lat, split=None) -> gpd.GeoDataFrame:
    frame = pd.DataFrame({"location_id": list(location_ids), "lon": lon, "lat": lat})
    frame["split"] = "" if split is None else list(split)
    return gpd.GeoDataFrame(frame, geometry=gpd.points_from_xy(frame.lon, frame.lat), crs=CRS)


def make_tiles(records: list[dict] | pd.DataFrame, geometry) -> gpd.GeoDataFrame:
    frame = _conform(pd.DataFrame(records), TILE_COLUMNS)
    if not isinstance(geometry, (np.ndarray, gpd.GeoSeries)):
        geometry = list(geometry)
    return gpd.GeoDataFrame(frame, geometry=geometry, crs=CRS)


# Layers go through Arrow (pyarrow): 2.5-3.5x faster than row by row for a 100,000-location
# index in both directions (benchmarks/bench_index.py).
def _write_layer(frame: pd.DataFrame, path: Path, name: str, replace: bool = False) -> None:
    if not isinstance(frame, gpd.GeoDataFrame):
        frame = pd.DataFrame(frame)
    pyogrio.write_dataframe(frame, path, layer=name, driver="GPKG", use_arrow=True,
                            layer_options={"OVERWRITE": "YES"} if replace else None)


def _read_layer(path: Path, name: str, spatial: bool) -> pd.DataFrame:
    return pyogrio.read_dataframe(path, layer=name, read_geometry=spatial, use_arrow=True)


def _write_all(path: Path, layers: dict[str, pd.DataFrame], replace: bool = False) -> dict:
    """Write the given layers; returns them by stored name, as written (neighbours in their
    stored form), for the Parquet copy."""
    written = {}
    for name, frame in layers.items():
        if frame is None:
            continue
        if name == NEIGHBOURS:
            written[NEIGHBOUR_SETS] = _write_neighbours(path, frame)
        else:
            _write_layer(frame, path, name, replace=replace)
            written[name] = frame
    return written


def _copy_layers(copies, written_gpkg: Path, written: dict) -> None:
    """The Parquet copies of the written layers that get one (:data:`COPIED`)."""
    for name in COPIED:
        if name in written:
            copies.add(written_gpkg, name, arrow_layer(written[name]))


def _write_meta(path: Path, meta: dict, copies: dict[str, str], replace: bool) -> None:
    """The ``metadata`` layer, last: with the digests of the layers that have a copy."""
    _write_layer(_meta_frame({**meta, COPY_KEY: copies} if copies else meta), path, "metadata",
                 replace=replace)


# --- the neighbour layer: one row per location on disk, one row per neighbour in memory ---------


def large_strings(values) -> pa.Array:
    """Ids as one Arrow large_string array. Arrow data is cast, not converted: ``pa.array`` of
    a chunked array goes through Python objects (0.6 s for 1M ids, against 0.02 s)."""
    if isinstance(values, pd.Series):
        values = pa.array(values.astype(str))  # pandas' str columns hand over their Arrow data
    if isinstance(values, pa.ChunkedArray):
        values = values.combine_chunks()
    if isinstance(values, pa.Array):
        return values.cast(pa.large_string())
    return pa.array(values, pa.large_string())


def neighbour_sets(location_ids, names, rows: np.ndarray, distance_m: np.ndarray) -> pa.Table:
    """The stored form of neighbour sets: row i is location ``location_ids[i]``, whose rank
    r + 1 neighbour is ``names[rows[i, r]]`` at ``distance_m[i, r]`` metres (null where
    ``rows[i, r]`` is -1: fewer neighbours). Columns ``location_id``, ``neighbour_id_1..K``,
    ``distance_m_1..K``."""
    names = large_strings(names)
    columns = {"location_id": large_strings(location_ids)}
    # One rank's column at a time: a transposed copy of all of them would double the memory.
    missing = [rows[:, r] < 0 for r in range(rows.shape[1])]
    missing = [mask if mask.any() else None for mask in missing]
    for r, mask in enumerate(missing):
        columns[f"neighbour_id_{r + 1}"] = names.take(
            pa.array(np.ascontiguousarray(rows[:, r]), mask=mask))
    for r, mask in enumerate(missing):
        columns[f"distance_m_{r + 1}"] = pa.array(
            np.ascontiguousarray(distance_m[:, r], dtype=np.float64), mask=mask)
    return pa.table(columns)


def _neighbour_sets_of(table: pd.DataFrame) -> pa.Table:
    """The stored form of a neighbour table (one row per neighbour): locations in order of
    first appearance. A (location, rank) given twice is a ValueError."""
    if table.empty:
        raise ValueError("an empty neighbour table")
    location = pa.array(table["location_id"].astype(str), pa.large_string())
    neighbour = pa.array(table["neighbour_id"].astype(str), pa.large_string())
    rank = table["rank"].to_numpy(dtype=np.int64)
    distance = table["distance_m"].to_numpy(dtype=np.float64)
    k = int(rank.max())
    if rank.min() < 1:
        raise ValueError(f"neighbour rank {rank.min()} (ranks start at 1)")
    count = len(table) // k
    firsts = location.take(pa.array(np.arange(count) * k))
    # The layout of neighbour_table and read_index: K rows per location, ranks in order.
    # Checking for it is cheap; factorising millions of strings is not.
    canonical = (len(table) == count * k
                 and np.array_equal(rank, np.tile(np.arange(1, k + 1), count))
                 and pc.all(pc.equal(location, firsts.take(pa.array(np.repeat(np.arange(count),
                                                                              k))))).as_py()
                 and pc.count_distinct(firsts).as_py() == count)
    if canonical:
        return neighbour_sets(firsts, neighbour, np.arange(count * k).reshape(count, k),
                              distance.reshape(count, k))
    codes, uniques = pd.factorize(np.asarray(location))
    cell = codes * k + rank - 1
    repeats = np.bincount(cell, minlength=len(uniques) * k)
    if repeats.max() > 1:
        first = np.flatnonzero(repeats > 1)[0]
        raise ValueError(f"location {uniques[first // k]!r} has neighbour rank "
                         f"{first % k + 1} more than once")
    rows = np.full(len(uniques) * k, -1)
    rows[cell] = np.arange(len(table))
    distance_m = np.full(len(uniques) * k, np.nan)
    distance_m[cell] = distance
    return neighbour_sets(uniques, neighbour, rows.reshape(-1, k), distance_m.reshape(-1, k))


def _long_neighbours(sets: pa.Table) -> pd.DataFrame:
    """The neighbour table of its stored form: location-major, ranks in order, nulls dropped.
    The ids stay in Arrow (pandas' ``str`` columns are Arrow arrays): no Python strings."""
    k = sum(name.startswith("neighbour_id_") for name in sets.column_names)
    count = sets.num_rows
    columns = [sets[f"neighbour_id_{r}"].combine_chunks() for r in range(1, k + 1)]
    if sum(column.nbytes for column in columns) >= 2**31:  # past 32-bit string offsets
        columns = [column.cast(pa.large_string()) for column in columns]
    location_major = pa.array((np.arange(count)[:, None] + count * np.arange(k)).ravel())
    neighbour = pa.concat_arrays(columns).take(location_major)
    long = pd.DataFrame({
        "location_id": pd.Series(sets["location_id"].combine_chunks()
                                 .take(pa.array(np.repeat(np.arange(count), k))), dtype=str),
        "rank": np.tile(np.arange(1, k + 1, dtype=np.int64), count),
        "neighbour_id": pd.Series(neighbour, dtype=str),
        "distance_m": np.column_stack([sets[f"distance_m_{r}"].to_numpy()
                                       for r in range(1, k + 1)]).ravel(),
    }, copy=False)
    if neighbour.null_count:
        long = long[neighbour.is_valid().to_numpy(zero_copy_only=False)].reset_index(drop=True)
    return long


def _long_view_sql(k: int) -> str:
    """The ``neighbours`` view: each location row crossed with ranks 1..K (location-major, as
    SQLite runs a CROSS JOIN with its left table outermost), fid numbering the rows."""
    ranks = " UNION ALL ".join(f"SELECT {r} AS rank" for r in range(1, k + 1))

    def pick(column: str) -> str:
        return "CASE r.rank " + " ".join(f"WHEN {r} THEN s.{column}_{r}"
                                         for r in range(1, k + 1)) + " END"

    return (f"CREATE VIEW {NEIGHBOURS} AS SELECT * FROM (SELECT (s.fid - 1) * {k} + r.rank AS fid, "
            f"s.location_id AS location_id, CAST(r.rank AS INTEGER) AS rank, "
            f"CAST({pick('neighbour_id')} AS TEXT) AS neighbour_id, "
            f"CAST({pick('distance_m')} AS REAL) AS distance_m "
            f"FROM {NEIGHBOUR_SETS} s CROSS JOIN ({ranks}) r) WHERE neighbour_id IS NOT NULL")


def _drop_long_neighbours(connection: sqlite3.Connection) -> None:
    """Remove the ``neighbours`` view, or the table of an index written before, with GDAL's
    bookkeeping rows for it (its triggers go with the table)."""
    kinds = dict(connection.execute("SELECT name, type FROM sqlite_master WHERE type IN "
                                    "('table', 'view')").fetchall())
    if NEIGHBOURS in kinds:
        connection.execute(f"DROP {kinds[NEIGHBOURS].upper()} {NEIGHBOURS}")
    for bookkeeping in ("gpkg_contents", "gpkg_ogr_contents", "gpkg_extensions",
                        "gpkg_data_columns"):
        if bookkeeping in kinds:
            connection.execute(f"DELETE FROM {bookkeeping} WHERE lower(table_name) = ?",
                               (NEIGHBOURS,))


UNSYNCED_OPTION = "OGR_SQLITE_SYNCHRONOUS"  # GDAL's setting of SQLite's PRAGMA synchronous


@contextmanager
def _unsynced():
    """GDAL's SQLite skips its fsyncs while an index is written. Every write here goes to a
    temporary file that is renamed into place only once whole and deleted on any failure, so a
    sync protects nothing; and after an update's copy of the index, the first sync flushed the
    whole copy to disk (3-4 s of a 1M-location `geotiles neighbours`; benchmarks/results/
    index.md)."""
    before = pyogrio.get_gdal_config_option(UNSYNCED_OPTION)
    pyogrio.set_gdal_config_options({UNSYNCED_OPTION: "OFF"})
    try:
        yield
    finally:
        pyogrio.set_gdal_config_options({UNSYNCED_OPTION: before})


@contextmanager
def _sql(path: Path):
    """A GeoPackage as the SQLite file it is, for what GDAL has no call for (views), committed
    and closed on leaving. Only ever a temporary file (see :func:`_unsynced`): no syncs."""
    connection = sqlite3.connect(path)
    connection.execute("PRAGMA synchronous = OFF")
    try:
        with connection:
            yield connection
    finally:
        connection.close()


def _write_neighbours(path: Path, table: pd.DataFrame | pa.Table) -> pa.Table:
    sets = table if isinstance(table, pa.Table) else _neighbour_sets_of(table)
    with _sql(path) as connection:
        _drop_long_neighbours(connection)
    pyogrio.write_arrow(sets, path, layer=NEIGHBOUR_SETS, driver="GPKG",
                        layer_options={"OVERWRITE": "YES"})
    with _sql(path) as connection:
        connection.execute(_long_view_sql(sets.num_columns // 2))
        connection.execute("INSERT INTO gpkg_contents (table_name, data_type, identifier, "
                           "description) VALUES (?, 'attributes', ?, ?)",
                           (NEIGHBOURS, NEIGHBOURS, f"one row per neighbour: a view of "
                                                    f"{NEIGHBOUR_SETS}"))
    return sets


def _read_neighbours(path: Path, names: set[str], copies: dict) -> pd.DataFrame | None:
    if NEIGHBOUR_SETS in copies:
        return _long_neighbours(read_copy(path, NEIGHBOUR_SETS, geometry=False))
    if NEIGHBOUR_SETS in names:
        return _long_neighbours(pyogrio.read_arrow(path, layer=NEIGHBOUR_SETS,
                                                   read_geometry=False)[1])
    if NEIGHBOURS in names:
        return _read_layer(path, NEIGHBOURS, spatial=False)
    return None


def _meta_frame(meta: dict) -> pd.DataFrame:
    return pd.DataFrame(
        {"key": list(meta), "value": [json.dumps(v, sort_keys=True) for v in meta.values()]}
    )


def write_index(
    directory: str | os.PathLike,
    locations: gpd.GeoDataFrame,
    tiles: gpd.GeoDataFrame,
    meta: dict,
    neighbours: pd.DataFrame | None = None,
    parquet: bool | None = None,
) -> Path:
    """Write a complete new index into ``directory`` atomically, with the Parquet copy when
    ``parquet`` (default: from :data:`PARQUET_MIN_ROWS` locations and tiles on); an older
    copy there is removed. ``directory`` is made if it does not exist."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    layers = {
        "locations": _conform(locations, LOCATION_COLUMNS),
        "tiles": _conform(tiles, TILE_COLUMNS),
        NEIGHBOURS: neighbours,
    }
    if parquet is None:
        parquet = len(locations) + len(tiles) >= PARQUET_MIN_ROWS
    target = index_path(directory)
    with atomic_file(target) as tmp, staged_copies(target, CRS) as copies, _unsynced():
        tmp.unlink()  # GDAL creates the GeoPackage itself
        written = _write_all(tmp, layers)
        if parquet:
            _copy_layers(copies, tmp, written)
        _write_meta(tmp, meta, copies.digests, replace=False)
    remove_stale(target, copies.digests)
    return target


def update_index(
    directory: str | os.PathLike,
    *,
    locations: gpd.GeoDataFrame | None = None,
    tiles: gpd.GeoDataFrame | None = None,
    neighbours: pd.DataFrame | pa.Table | None = None,
    meta: dict | None = None,
    parquet: bool | None = None,
) -> Path:
    """Replace some layers of an existing index (and merge ``meta`` keys), atomically.

    ``neighbours`` is the table of one row per neighbour, or its stored form from
    :func:`neighbour_sets` (what ``geotiles neighbours`` passes: no conversion at all).

    The untouched layers are carried over by copying the file, not by reading and rewriting
    them, so adding neighbours to a million-tile index does not rewrite its tiles. The update
    holds the dataset's lock; a caller that read the index to compute the update should hold
    it from before that read (``with locked(directory):``), so no concurrent update is lost.

    The Parquet copy of each replaced layer is written when ``parquet`` (default: when the
    index has a copy, which ``write_index`` decides); the copies of untouched layers that
    match the index are kept, any others removed.
    """
    with locked(directory):
        return _update_index(directory, locations, tiles, neighbours, meta, parquet)


def _update_index(directory, locations, tiles, neighbours, meta, parquet) -> Path:
    target = index_path(directory)
    merged_meta = _stored_meta(target)
    recorded = merged_meta.pop(COPY_KEY, {})
    merged_meta.update(meta or {})
    carried = matching_copies(target, recorded)
    layers = {
        "locations": None if locations is None else _conform(locations, LOCATION_COLUMNS),
        "tiles": None if tiles is None else _conform(tiles, TILE_COLUMNS),
        NEIGHBOURS: neighbours,
    }
    if parquet is None:
        parquet = bool(recorded)
    with atomic_file(target) as tmp, staged_copies(target, CRS) as copies, _unsynced():
        shutil.copyfile(target, tmp)
        written = _write_all(tmp, layers, replace=True)
        if parquet:
            _copy_layers(copies, tmp, written)
        kept = ({name: digest for name, digest in carried.items() if name not in written}
                | copies.digests) if parquet else {}
        _write_meta(tmp, merged_meta, kept, replace=True)
    remove_stale(target, kept)
    return target


def _existing_gpkg(directory: str | os.PathLike) -> Path:
    """The index file of a directory (or a .gpkg path itself); InputError when there is none."""
    path = Path(directory)
    if path.suffix != ".gpkg":
        path = index_path(path)
    if not path.is_file():
        raise InputError(path, "no index here (run `geotiles cut` first)")
    return path


def _stored_meta(path: Path) -> dict:
    """The ``metadata`` layer as stored, with the digests of the Parquet copies."""
    rows = _read_layer(path, "metadata", spatial=False)
    return {k: json.loads(v) for k, v in zip(rows["key"], rows["value"])}


def read_index_meta(path: str | os.PathLike) -> dict:
    """Only the ``metadata`` layer of an index (a directory or its .gpkg)."""
    meta = _stored_meta(_existing_gpkg(path))
    meta.pop(COPY_KEY, None)  # bookkeeping of this module, not how the dataset was made
    return meta


def read_locations(directory: str | os.PathLike) -> pd.DataFrame:
    """Only the attributes of the ``locations`` layer (lon/lat are the positions): what a
    command about places (neighbours) needs, without reading every tile or point geometry."""
    path = _existing_gpkg(directory)
    try:
        copies = matching_copies(path, _stored_meta(path).get(COPY_KEY, {}))
        frame = _layer(path, "locations", False, copies)
    except Exception as exc:  # pyogrio raises its own DataSourceError subclasses
        raise InputError(path, f"not a readable GeoPackage ({exc})") from exc
    return _conform(frame, LOCATION_COLUMNS)


def _layer(path: Path, name: str, geometry: bool, copies: dict) -> pd.DataFrame:
    """A layer from its Parquet copy where that matches the GeoPackage, else from the GeoPackage."""
    if name in copies:
        return read_copy(path, name, geometry)
    return _read_layer(path, name, spatial=geometry)


def read_index(directory: str | os.PathLike, *, geometry: bool = True,
               neighbours: bool = True) -> Index:
    """Read ``directory/index.gpkg`` (or a .gpkg path) into an :class:`Index`.

    ``geometry=False`` skips the footprints and points (``locations`` and ``tiles`` are then
    plain DataFrames; lon/lat are still there): for readers of ids, positions and paths, which
    at millions of tiles would otherwise spend most of the read decoding polygons.
    ``neighbours=False`` leaves ``Index.neighbours`` None. Layers come from the Parquet copy
    where it matches the GeoPackage (:mod:`geotiles.index_parquet`); the frames are the same.
    """
    path = _existing_gpkg(directory)
    try:
        names = {row[0] for row in pyogrio.list_layers(path)}
    except Exception as exc:  # pyogrio raises its own DataSourceError subclasses
        raise InputError(path, f"not a readable GeoPackage ({exc})") from exc
    missing = {"locations", "tiles", "metadata"} - names
    if missing:
        raise InputError(path, f"index lacks the layer(s) {', '.join(sorted(missing))}")
    meta = _stored_meta(path)
    copies = matching_copies(path, meta.pop(COPY_KEY, {}))
    locations = _conform(_layer(path, "locations", geometry, copies), LOCATION_COLUMNS)
    tiles = _conform(_layer(path, "tiles", geometry, copies), TILE_COLUMNS)
    table = _read_neighbours(path, names, copies) if neighbours else None
    if table is not None:
        table = _conform(table, NEIGHBOUR_COLUMNS)
    if geometry:
        locations = gpd.GeoDataFrame(locations, geometry="geometry", crs=CRS)
        tiles = gpd.GeoDataFrame(tiles, geometry="geometry", crs=CRS)
    return Index(root=path.parent.resolve(), locations=locations, tiles=tiles,
                 neighbours=table, meta=meta)
