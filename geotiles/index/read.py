"""Reading an index: the whole of it into an :class:`~geotiles.index.schema.Index`, or only its
metadata or its locations. Layers come from the Parquet copy where it matches the GeoPackage
(:mod:`geotiles.index_parquet`), else from the GeoPackage, whose numbers SQLite is then asked
about too (:func:`geotiles.index.validate.check_stored_numbers`)."""

from __future__ import annotations

import os
from pathlib import Path

import geopandas as gpd
import pandas as pd
import pyarrow as pa
import pyogrio

from ..errors import InputError
from ..index_parquet import COPY_KEY, matching_copies, read_copy
from .neighbour_layer import _long_neighbours
from .schema import (
    CRS,
    LOCATION_COLUMNS,
    NEIGHBOUR_COLUMNS,
    NEIGHBOUR_SETS,
    NEIGHBOURS,
    TILE_COLUMNS,
    Index,
    index_path,
)
from .validate import (
    STORED_NUMBERS,
    check_locations,
    check_neighbour_numbers,
    check_neighbours,
    check_stored_numbers,
    check_tiles,
    conformed,
    parsed_meta,
)


def _read_layer(path: Path, name: str, spatial: bool) -> pd.DataFrame:
    # Through Arrow, as the writer writes: see geotiles.index.write._write_layer.
    return pyogrio.read_dataframe(path, layer=name, read_geometry=spatial, use_arrow=True)


def _read_neighbours(path: Path, names: set[str], copies: dict) -> pd.DataFrame | None:
    if NEIGHBOUR_SETS in copies:
        return _long_neighbours(read_copy(path, NEIGHBOUR_SETS, geometry=False))
    layer = NEIGHBOUR_SETS if NEIGHBOUR_SETS in names else NEIGHBOURS if NEIGHBOURS in names else None
    if layer is None:
        return None
    if layer == NEIGHBOUR_SETS:
        table = _long_neighbours(pyogrio.read_arrow(path, layer=NEIGHBOUR_SETS,
                                                    read_geometry=False)[1])
    else:
        table = _read_layer(path, NEIGHBOURS, spatial=False)
    check_neighbour_numbers(table, path, layer)
    return table


def _existing_gpkg(directory: str | os.PathLike) -> Path:
    """The index file of a directory (or a .gpkg path itself); InputError when there is none."""
    path = Path(directory)
    if path.suffix != ".gpkg":
        path = index_path(path)
    if not path.is_file():
        raise InputError(path, "no index here (run `geotiles cut` first)")
    return path


def _stored_meta(path: Path) -> dict:
    """The ``metadata`` layer as stored, with the digests of the Parquet copies (dropped where
    an edit left them other than a mapping of layers to digests: the GeoPackage is then read)."""
    rows = _read_layer(path, "metadata", spatial=False)
    if "key" not in rows.columns or "value" not in rows.columns:
        raise InputError(path, "metadata lacks its key and value columns")
    meta = parsed_meta(rows["key"], rows["value"], path)
    copies = meta.get(COPY_KEY, {})
    if not isinstance(copies, dict) or not all(isinstance(v, str) for v in copies.values()):
        meta.pop(COPY_KEY)
    return meta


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
    except InputError:
        raise
    except Exception as exc:  # pyogrio raises its own DataSourceError subclasses
        raise InputError(path, f"not a readable GeoPackage ({exc})") from exc
    frame = conformed(frame, LOCATION_COLUMNS, "locations", path)
    check_locations(frame, path)
    return frame


def _layer(path: Path, name: str, geometry: bool, copies: dict) -> pd.DataFrame:
    """A layer from its Parquet copy where that matches the GeoPackage, else from the GeoPackage
    (also where the copy's stamp matches and its data does not read: the copy only saves time)."""
    if name in copies:
        try:
            return read_copy(path, name, geometry)
        except (OSError, pa.ArrowException):
            pass
    frame = _read_layer(path, name, spatial=geometry)
    check_stored_numbers(path, name, *STORED_NUMBERS[name])
    return frame


def read_index(directory: str | os.PathLike, *, geometry: bool = True,
               neighbours: bool = True) -> Index:
    """Read ``directory/index.gpkg`` (or a .gpkg path) into an :class:`Index`.

    ``geometry=False`` skips the footprints and points (``locations`` and ``tiles`` are then
    plain DataFrames; lon/lat are still there): for readers of ids, positions and paths, which
    at millions of tiles would otherwise spend most of the read decoding polygons.
    ``neighbours=False`` leaves ``Index.neighbours`` None. Layers come from the Parquet copy
    where it matches the GeoPackage (:mod:`geotiles.index_parquet`); the frames are the same.
    What the tools depend on is checked (:mod:`geotiles.index.validate`): an index another
    program edited into nonsense is one InputError naming the layer, column and row.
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
    locations = conformed(_layer(path, "locations", geometry, copies), LOCATION_COLUMNS,
                          "locations", path)
    tiles = conformed(_layer(path, "tiles", geometry, copies), TILE_COLUMNS, "tiles", path)
    check_tiles(tiles, check_locations(locations, path), path)
    table = _read_neighbours(path, names, copies) if neighbours else None
    if table is not None:
        table = conformed(table, NEIGHBOUR_COLUMNS, "neighbours", path)
        check_neighbours(table, path)
    if geometry:
        locations = gpd.GeoDataFrame(locations, geometry="geometry", crs=CRS)
        tiles = gpd.GeoDataFrame(tiles, geometry="geometry", crs=CRS)
    return Index(root=path.parent.resolve(), locations=locations, tiles=tiles,
                 neighbours=table, meta=meta)
