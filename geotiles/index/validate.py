"""What an index read back must hold before any tool uses it, checked in one place.

An index is data that other programs may have edited (QGIS, ogr2ogr, sqlite3, a script), so
every reader (:func:`geotiles.index.read_index`, :func:`geotiles.index.read_locations`) checks
what the tools depend on and refuses the first fault in one :class:`InputError` naming the
GeoPackage, the layer and column, the value and the row (``locations.lon: 200 is outside
[-180, 180] (location r0003c0004)``), instead of computing neighbours 10,000 km away from it:

- the columns every reader needs are there (:data:`REQUIRED`; the others are optional and
  filled in for older indexes, :func:`geotiles.index.schema._conform`) and convert to their
  types;
- locations: ids non-empty and unique, lon in [-180, 180], lat in [-90, 90], both finite;
- tiles: ids non-empty and unique, each naming a known location, a platform of
  :data:`PLATFORMS`; where present (null is "not known"), finite numbers in
  the ranges of :data:`TILE_RANGES`; the frames of a flight (``sequence_id`` set) numbered
  once each, with finite times that do not run backwards;
- neighbours: ranks from 1, finite distances of at least 0 m (that the ids name locations of
  the index is checked where they are used, :func:`geotiles.neighbours.neighbour_tensors`:
  a 16M-row membership test would cost more than the rest together);
- metadata: every value JSON, the recorded image folders a list of paths;
- numbers stored as numbers (:func:`check_stored_numbers`): SQLite keeps whatever a plain
  ``UPDATE`` gives a column, and GDAL reads text or a blob in a REAL or INTEGER column as the
  number its text starts with, else 0 (``lon = 'abc'`` reads as longitude 0, a valid one). So
  where a layer is read from the GeoPackage itself (not from its Parquet copy, whose columns
  are typed), its numeric columns of :data:`STORED_NUMBERS` are scanned with SQLite for a value
  stored as text or a blob: ``locations.lon: the text 'abc' is not a number (location
  'r0000c0003')``.

Every check is a few numpy or Arrow operations over whole columns: at 1M locations and 3M tiles
they cost a small share of the read (benchmarks/results/validate.md: 1.2 % of
``read_index(DIR)``, which reads locations and tiles from the Parquet copy). The SQLite scan of
the GeoPackage's numbers is one pass over the rows of each layer it reads, a larger share of a
read of the GeoPackage itself: with it the checks are 11 % of such a read at 1M locations
(0.9 s of 9 s CPU), 14 % at 100,000 (an index without the copy). Where tile images may lie is checked when one is opened
(:meth:`geotiles.index.schema.Index.image_path`). Text read from the index (ids) is quoted,
cut short, never run.

Not caught:

- text in a neighbour distance (``neighbour_sets.distance_m_N``, an older index's
  ``neighbours.distance_m``) that starts with a number: that layer, read from the GeoPackage
  even where the others have a copy, is scanned only for the columns where a distance of
  exactly 0 m was read (what GDAL makes of text that does not start with a number, of an
  empty text and of a blob): a scan of every distance column would take the checks of
  ``read_index(DIR)`` from 1.2 % of it to 7.8 % (0.49 s of 7.5 s CPU at 1M locations, k = 16),
  past the 5 % they may cost. ``'12abc'`` there reads as 12 m;
- an edit made to the GeoPackage with plain SQLite, which GDAL's ``last_change`` does not see,
  is not seen by readers of the Parquet copy either (:mod:`geotiles.index_parquet`): they read
  the copy, which holds the layer as it was written.
"""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc

from ..errors import QUOTED, InputError, quoted
from ..limits import MAX_ALTITUDE_M
from .schema import IMAGE_ROOTS, LOCATION_COLUMNS, NEIGHBOURS, TILE_COLUMNS, _conform

REQUIRED = {
    "locations": ("location_id", "lon", "lat"),
    "tiles": ("tile_id", "location_id", "platform"),
    "neighbours": ("location_id", "rank", "neighbour_id", "distance_m"),
}
PLATFORMS = ("satellite", "uav")
LOCATION_RANGES = {"lon": (-180.0, 180.0), "lat": (-90.0, 90.0)}
# Where present: null is "not known" (a satellite tile's heading, an older index's centre).
TILE_RANGES = {
    "lon": (-180.0, 180.0),
    "lat": (-90.0, 90.0),
    "heading_deg": (-360.0, 360.0),
    "compass_deg": (-360.0, 360.0),  # a flight's reported heading (geotiles.compass), optional
    "altitude_m": (0.0, MAX_ALTITUDE_M),
    "gsd_m": (0.0, 100_000.0),
    "nodata_fraction": (0.0, 1.0),
    "scale": (0.0, 1e9),
    "time_s": (0.0, 1e9),
}
# Numeric columns of each layer that SQLite is asked about (where read from the GeoPackage):
# layer: (columns, id column, what one row is called in a message).
STORED_NUMBERS = {
    "locations": ([n for n, kind in LOCATION_COLUMNS.items() if kind is not str], "location_id",
                  "location"),
    "tiles": ([n for n, kind in TILE_COLUMNS.items() if kind is not str], "tile_id", "tile"),
}


def _number(value: object) -> str:
    return "null" if pd.isna(value) else f"{float(value):g}"


def conformed(frame: pd.DataFrame, columns: dict, layer: str, path: Path) -> pd.DataFrame:
    """``frame`` with the schema's columns and types (:func:`_conform`), once its required
    columns are known to be there; a column whose values do not convert is an InputError."""
    missing = [name for name in REQUIRED[layer] if name not in frame.columns]
    if missing:
        raise InputError(path, f"{layer} lacks the column {missing[0]}, which every reader needs")
    try:
        return _conform(frame, columns)
    except (ValueError, TypeError):
        pass
    for name, kind in columns.items():  # which column did not convert
        if name in frame.columns and kind is not str:
            try:
                frame[name].astype(kind)
            except (ValueError, TypeError):
                what = "numbers" if kind is float else "whole numbers"
                raise InputError(path, f"{layer}.{name}: holds values that are not {what}") from None
    raise InputError(path, f"{layer}: columns of the wrong types")


def _arrow(values: pd.Series) -> pa.Array | pa.ChunkedArray:
    """A str column as Arrow, without a copy where pandas keeps it in Arrow already."""
    return pa.array(values if values.dtype != object else values.astype(str), pa.large_string())


def _first(mask: pa.Array | pa.ChunkedArray | np.ndarray) -> int | None:
    """The first row where ``mask`` is true, or None (Arrow masks stay in Arrow: no copy)."""
    if isinstance(mask, np.ndarray):
        rows = np.flatnonzero(mask)
        return int(rows[0]) if len(rows) else None
    return pc.index(mask, True).as_py() if pc.any(mask).as_py() else None


def _ascending(text: pa.Array | pa.ChunkedArray) -> bool:
    """Whether every value sorts after the one before: then no two are equal. Writers of this
    package write ids in order (a grid's row-major ids), and comparing neighbours costs a
    hundredth of a hash table's build (benchmarks/results/validate.md)."""
    return len(text) < 2 or pc.all(pc.less(text[:-1], text[1:])).as_py()


def _check_ids(values: pd.Series, layer: str, column: str, path: Path) -> pa.Array | pa.ChunkedArray:
    """Ids non-empty and unique; returns them as Arrow (for the membership test of tiles)."""
    ids = _arrow(values)
    empty = _first(pc.equal(ids, ""))
    if empty is not None:
        raise InputError(path, f"{layer}.{column}: empty in row {empty + 1}")
    # Otherwise a hash of every id: Arrow's unique, 2x faster than pandas' (which makes Python
    # strings of them) and than Arrow's count_distinct.
    if not _ascending(ids) and len(pc.unique(ids)) != len(ids):
        repeated = values[values.duplicated()].iloc[0]
        raise InputError(path, f"{layer}.{column}: {quoted(repeated)} appears more than once")
    return ids


def _check_ranges(frame: pd.DataFrame, ranges: dict, layer: str, label: str, ids: pd.Series,
                  path: Path, *, required: tuple[str, ...] = ()) -> None:
    for column, (low, high) in ranges.items():
        if column not in frame.columns:  # an optional column no writer of this index made
            continue
        values = frame[column].to_numpy(dtype=np.float64, na_value=np.nan)
        if len(values) == 0:
            continue
        # The extremes first (fmin/fmax skip NaN, an infinity lies past either bound): the
        # row-by-row mask only for a column that fails.
        missing = column in required and np.isnan(values.min())
        lowest, highest = np.fmin.reduce(values), np.fmax.reduce(values)  # NaN where all are
        if not missing and (np.isnan(lowest) or low <= lowest and highest <= high):
            continue
        # NaN compares false both ways: a null is refused only where the column is required.
        bad = np.isinf(values) | (values < low) | (values > high)
        if column in required:
            bad |= np.isnan(values)
        row = _first(bad)
        what = "is not a finite number" if not np.isfinite(values[row]) else (
            f"is outside [{low:g}, {high:g}]")
        raise InputError(path, f"{layer}.{column}: {_number(values[row])} {what} "
                               f"({label} {quoted(ids.iloc[row])})")


def check_locations(locations: pd.DataFrame, path: Path) -> pa.Array:
    """The locations layer (conformed); returns its ids as Arrow."""
    ids = _check_ids(locations["location_id"], "locations", "location_id", path)
    _check_ranges(locations, LOCATION_RANGES, "locations", "location", locations["location_id"],
                  path, required=tuple(LOCATION_RANGES))
    return ids


def check_tiles(tiles: pd.DataFrame, location_ids: pa.Array, path: Path) -> None:
    """The tiles layer (conformed), against the ids of the locations layer."""
    tile_ids = tiles["tile_id"]
    _check_ids(tile_ids, "tiles", "tile_id", path)
    row = _unknown_location(_arrow(tiles["location_id"]), location_ids)
    if row is not None:
        raise InputError(path, f"tiles.location_id: {quoted(tiles['location_id'].iloc[row])} "
                               f"is not in the locations layer (tile {quoted(tile_ids.iloc[row])})")
    row = _first(pc.invert(pc.is_in(_arrow(tiles["platform"]), value_set=pa.array(PLATFORMS))))
    if row is not None:
        raise InputError(path, f"tiles.platform: {quoted(tiles['platform'].iloc[row])} is not "
                               f"one of {', '.join(PLATFORMS)} (tile {quoted(tile_ids.iloc[row])})")
    _check_ranges(tiles, TILE_RANGES, "tiles", "tile", tile_ids, path)
    _check_frames(tiles, path)


def _unknown_location(named: pa.Array, location_ids: pa.Array) -> int | None:
    """The first row of ``named`` whose id is not one of ``location_ids``, or None. A location's
    tiles follow one another, so each run of one id is looked up once; where the runs are the
    locations themselves, in their order, no lookup is needed."""
    if len(named) == 0:
        return None
    changes = pc.indices_nonzero(pc.not_equal(named[1:], named[:-1])).to_numpy()
    starts = np.r_[0, changes + 1]
    runs = named.take(pa.array(starts))
    if len(runs) == len(location_ids) and pc.all(pc.equal(runs, location_ids)).as_py():
        return None
    run = _first(pc.invert(pc.is_in(runs, value_set=location_ids)))
    return None if run is None else int(starts[run])


def _check_frames(tiles: pd.DataFrame, path: Path) -> None:
    """The frames of flights: each numbered once in its sequence, timed, in time order."""
    in_flight = pc.not_equal(_arrow(tiles["sequence_id"]), "")
    if not pc.any(in_flight).as_py():
        return
    in_flight = np.asarray(in_flight)
    frames = tiles.loc[in_flight, ["tile_id", "sequence_id", "frame", "time_s"]]
    number = frames["frame"].to_numpy(dtype=np.float64, na_value=np.nan)
    time_s = frames["time_s"].to_numpy(dtype=np.float64, na_value=np.nan)
    for column, values in (("frame", number), ("time_s", time_s)):
        row = _first(~np.isfinite(values) | (values < 0))
        if row is not None:
            raise InputError(path, f"tiles.{column}: {_number(values[row])} for a frame of flight "
                                   f"{quoted(frames['sequence_id'].iloc[row])}, which needs a "
                                   f"number of at least 0 (tile {quoted(frames['tile_id'].iloc[row])})")
    ordered = frames.assign(frame=number).sort_values(["sequence_id", "frame"], kind="stable")
    same = (ordered["sequence_id"].to_numpy() == np.roll(ordered["sequence_id"].to_numpy(), 1))
    same[0] = False
    step = ordered["frame"].to_numpy() - np.roll(ordered["frame"].to_numpy(), 1)
    back = ordered["time_s"].to_numpy(dtype=np.float64) - np.roll(
        ordered["time_s"].to_numpy(dtype=np.float64), 1)
    for problem, mask in (("is numbered twice", same & (step == 0)),
                          ("is timed before the frame before it", same & (back < 0))):
        row = _first(mask)
        if row is not None:
            raise InputError(path, f"tiles.frame: frame {ordered['frame'].iloc[row]:g} of flight "
                                   f"{quoted(ordered['sequence_id'].iloc[row])} {problem} "
                                   f"(tile {quoted(ordered['tile_id'].iloc[row])})")


def check_neighbours(table: pd.DataFrame, path: Path) -> None:
    """The neighbour table (conformed, one row per neighbour)."""
    rank = table["rank"].to_numpy()
    distance = table["distance_m"].to_numpy(dtype=np.float64)
    if len(rank) == 0 or (rank.min() >= 1 and distance.min() >= 0 and distance.max() < np.inf):
        return  # min() is NaN where any distance is: NaN >= 0 is false
    for column, bad, what in (("rank", rank < 1, "is below 1"),
                              ("distance_m", ~np.isfinite(distance) | (distance < 0),
                               "is not a finite distance of at least 0 m")):
        row = _first(bad)
        if row is not None:
            value = rank[row] if column == "rank" else _number(distance[row])
            raise InputError(path, f"neighbours.{column}: {value} {what} (location "
                                   f"{quoted(table['location_id'].iloc[row])})")


def parsed_meta(keys: pd.Series, values: pd.Series, path: Path) -> dict:
    """The ``metadata`` layer's key/value rows as a dict of JSON values, checked."""
    meta = {}
    for key, value in zip(keys, values):
        try:
            meta[str(key)] = json.loads(value)
        except (TypeError, ValueError):
            raise InputError(path, f"metadata.{quoted(key)}: its value is not JSON") from None
    roots = meta.get(IMAGE_ROOTS, [])
    if not isinstance(roots, list) or not all(isinstance(r, str) and r for r in roots):
        raise InputError(path, f"metadata.{IMAGE_ROOTS}: not a list of folder paths")
    return meta



def _numeric_affinity(declared: str) -> bool:
    """Whether SQLite gives a column of this declared type INTEGER, REAL or NUMERIC affinity
    (https://sqlite.org/datatype3.html, 3.1): GDAL reads such a column as numbers. A TEXT
    column is read as text, which :func:`conformed` converts or refuses."""
    declared = declared.upper()
    if "INT" in declared:
        return True
    return not any(word in declared for word in ("CHAR", "CLOB", "TEXT", "BLOB")) and declared != ""


def _identifier(name: str) -> str:
    """A table or column name quoted for SQL."""
    return '"' + name.replace('"', '""') + '"'


def check_stored_numbers(path: Path, layer: str, columns: Sequence[str], id_column: str,
                         label: str) -> None:
    """No value of ``columns`` (those of them that ``layer`` holds, with a numeric type) of the
    GeoPackage's table ``layer`` is stored as text or a blob, which GDAL would read as a number
    (module notes). One pass of SQLite over the table (read-only); the row of a fault is then
    looked up by its rowid to name the column, the value (cut short) and the row's id."""
    try:
        connection = sqlite3.connect(f"{Path(path).resolve().as_uri()}?mode=ro", uri=True)
    except sqlite3.Error as exc:
        raise InputError(path, f"not a readable GeoPackage ({exc})") from None
    try:
        kinds = dict(connection.execute(
            "SELECT name, type FROM pragma_table_info(?) WHERE ? IN "
            "(SELECT name FROM sqlite_master WHERE type = 'table')", (layer, layer)).fetchall())
        numeric = [c for c in columns if c in kinds and _numeric_affinity(kinds[c] or "")]
        if not numeric:
            return
        # In a column of numeric affinity, text and blobs sort after every number and a null
        # compares as null, so ``c >= ''`` holds exactly for values stored as text or blobs
        # (the literal stays text: '' is not a well-formed number). A third of the cost of
        # typeof(c) NOT IN (...) (benchmarks/results/validate.md).
        table, sql_columns = _identifier(layer), [_identifier(c) for c in numeric]
        stored_as_text = " OR ".join(f"{c} >= ''" for c in sql_columns)
        found = connection.execute(
            f"SELECT rowid FROM {table} WHERE {stored_as_text} LIMIT 1").fetchone()
        if found is None:
            return
        row_id = f"substr(CAST({_identifier(id_column)} AS TEXT), 1, {QUOTED + 1})"
        for name, column in zip(numeric, sql_columns):
            kind, text, size, named = connection.execute(
                f"SELECT typeof({column}), CASE typeof({column}) WHEN 'text' THEN "
                f"substr({column}, 1, {QUOTED + 1}) END, length(CAST({column} AS BLOB)), "
                f"{row_id} FROM {table} WHERE rowid = ?", found).fetchone()
            if kind in ("text", "blob"):
                what = f"the text {quoted(text)}" if kind == "text" else f"a blob of {size} bytes"
                raise InputError(path, f"{layer}.{name}: {what} is not a number "
                                       f"({label} {quoted(named)})")
    except sqlite3.Error as exc:
        raise InputError(path, f"not a readable GeoPackage ({exc})") from None
    finally:
        connection.close()


def check_neighbour_numbers(table: pd.DataFrame, path: Path, layer: str) -> None:
    """:func:`check_stored_numbers` for a neighbour layer read from the GeoPackage (``table``:
    the long form read), asking only about the columns where a distance of exactly 0 m was
    read, which is what GDAL makes of a text without a leading number or of a blob (module
    notes: a scan of every column costs more than the rest of the checks together)."""
    if "distance_m" not in table.columns or not pd.api.types.is_numeric_dtype(table["distance_m"]):
        return  # a column that is not read as numbers: conformed() converts or refuses it
    zero = table["distance_m"].to_numpy(dtype=np.float64, na_value=np.nan) == 0
    if not zero.any():
        return
    if layer == NEIGHBOURS:  # an older index: one row per neighbour
        columns = ["distance_m"]
    else:
        ranks = np.unique(table["rank"].to_numpy()[zero])
        columns = [f"distance_m_{int(rank)}" for rank in ranks]
    check_stored_numbers(path, layer, columns, "location_id", "location")
