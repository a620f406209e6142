"""The neighbour layer: one row per location on disk (``neighbour_sets``, with ``neighbours``
a SQL view of it in the long form), one row per neighbour in memory."""

from __future__ import annotations

import sqlite3

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
from numpy.typing import ArrayLike

from .schema import NEIGHBOUR_SETS, NEIGHBOURS


def large_strings(values: ArrayLike | pd.Series | pa.Array | pa.ChunkedArray) -> pa.Array:
    """Ids as one Arrow large_string array. Arrow data is cast, not converted: ``pa.array`` of
    a chunked array goes through Python objects (0.6 s for 1M ids, against 0.02 s)."""
    if isinstance(values, pd.Series):
        values = pa.array(values.astype(str))  # pandas' str columns hand over their Arrow data
    if isinstance(values, pa.ChunkedArray):
        values = values.combine_chunks()
    if isinstance(values, pa.Array):
        return values.cast(pa.large_string())
    return pa.array(values, pa.large_string())


def neighbour_sets(location_ids: ArrayLike | pd.Series | pa.Array | pa.ChunkedArray,
                   names: ArrayLike | pd.Series | pa.Array | pa.ChunkedArray, rows: np.ndarray,
                   distance_m: np.ndarray) -> pa.Table:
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

