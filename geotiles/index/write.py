"""Writing an index: a whole new one (:func:`write_index`) or some of its layers replaced in an
existing one (:func:`update_index`), each in one rename of a temporary file."""

from __future__ import annotations

import json
import os
import shutil
import sqlite3
from contextlib import contextmanager
from pathlib import Path

import geopandas as gpd
import pandas as pd
import pyarrow as pa
import pyogrio

from ..index_parquet import COPIED, COPY_KEY, arrow_layer, matching_copies, remove_stale, staged_copies
from ..outputs import atomic_file, locked
from .neighbour_layer import _drop_long_neighbours, _long_view_sql, _neighbour_sets_of
from .read import _stored_meta
from .schema import (
    CRS,
    LOCATION_COLUMNS,
    NEIGHBOUR_SETS,
    NEIGHBOURS,
    PARQUET_MIN_ROWS,
    TILE_COLUMNS,
    _conform,
    index_path,
    make_tiles,
)


# Layers go through Arrow (pyarrow): 2.5-3.5x faster than row by row for a 100,000-location
# index in both directions (benchmarks/bench_index.py).
def _write_layer(frame: pd.DataFrame, path: Path, name: str, replace: bool = False) -> None:
    if not isinstance(frame, gpd.GeoDataFrame):
        frame = pd.DataFrame(frame)
    pyogrio.write_dataframe(frame, path, layer=name, driver="GPKG", use_arrow=True,
                            layer_options={"OVERWRITE": "YES"} if replace else None)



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



def with_tiles_replaced(tiles: gpd.GeoDataFrame, replaced: pd.Series,
                        records: list[dict]) -> gpd.GeoDataFrame:
    """``tiles`` less the rows ``replaced`` (a boolean mask), then a row per record: a dict of
    tile columns with the footprint under ``geometry`` (what a rerun into the same folder
    writes in place of what the run before wrote)."""
    new_tiles = make_tiles([{k: v for k, v in r.items() if k != "geometry"} for r in records],
                           [r["geometry"] for r in records])
    kept = tiles[~replaced]
    return new_tiles if kept.empty else pd.concat([kept, new_tiles], ignore_index=True)
