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
- ``neighbours``: table; ``location_id``, ``rank`` (1..K), ``neighbour_id``, ``distance_m``.
- ``metadata``: table of ``key``/``value`` (JSON) pairs: how the dataset was made.

Every write goes to a temporary file that replaces the index in one rename, so a reader never
sees half an index and an interrupted command leaves the previous index intact.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import geopandas as gpd
import numpy as np
import pandas as pd
import pyogrio

from .errors import InputError
from .outputs import atomic_file, locked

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
SPATIAL_LAYERS = ("locations", "tiles")
TABLE_LAYERS = ("neighbours", "metadata")


@dataclass
class Index:
    """An index read into memory. ``root`` is the directory that image paths are relative to."""

    root: Path
    locations: gpd.GeoDataFrame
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
    """Add missing optional columns, order and type them, so every writer yields one schema."""
    frame = frame.copy()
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
    return gpd.GeoDataFrame(frame, geometry=list(geometry), crs=CRS)


# Layers go through Arrow (pyarrow): 2.5-3.5x faster than row by row for a 100,000-location
# index in both directions (benchmarks/bench_index.py).
def _write_layer(frame: pd.DataFrame, path: Path, name: str, replace: bool = False) -> None:
    if not isinstance(frame, gpd.GeoDataFrame):
        frame = pd.DataFrame(frame)
    pyogrio.write_dataframe(frame, path, layer=name, driver="GPKG", use_arrow=True,
                            layer_options={"OVERWRITE": "YES"} if replace else None)


def _read_layer(path: Path, name: str, spatial: bool) -> pd.DataFrame:
    return pyogrio.read_dataframe(path, layer=name, read_geometry=spatial, use_arrow=True)


def _write_all(path: Path, layers: dict[str, pd.DataFrame]) -> None:
    for name, frame in layers.items():
        if frame is not None:
            _write_layer(frame, path, name)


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
) -> Path:
    """Write a complete new index into ``directory`` atomically."""
    directory = Path(directory)
    layers = {
        "locations": _conform(locations, LOCATION_COLUMNS),
        "tiles": _conform(tiles, TILE_COLUMNS),
        "neighbours": None if neighbours is None else _conform(neighbours, NEIGHBOUR_COLUMNS),
        "metadata": _meta_frame(meta),
    }
    target = index_path(directory)
    with atomic_file(target) as tmp:
        tmp.unlink()  # GDAL creates the GeoPackage itself
        _write_all(tmp, layers)
    return target


def update_index(
    directory: str | os.PathLike,
    *,
    locations: gpd.GeoDataFrame | None = None,
    tiles: gpd.GeoDataFrame | None = None,
    neighbours: pd.DataFrame | None = None,
    meta: dict | None = None,
) -> Path:
    """Replace some layers of an existing index (and merge ``meta`` keys), atomically.

    The untouched layers are carried over by copying the file, not by reading and rewriting
    them, so adding neighbours to a million-tile index does not rewrite its tiles. The update
    holds the dataset's lock; a caller that read the index to compute the update should hold
    it from before that read (``with locked(directory):``), so no concurrent update is lost.
    """
    with locked(directory):
        return _update_index(directory, locations, tiles, neighbours, meta)


def _update_index(directory, locations, tiles, neighbours, meta) -> Path:
    target = index_path(directory)
    merged_meta = read_index_meta(target)
    merged_meta.update(meta or {})
    layers = {
        "locations": None if locations is None else _conform(locations, LOCATION_COLUMNS),
        "tiles": None if tiles is None else _conform(tiles, TILE_COLUMNS),
        "neighbours": None if neighbours is None else _conform(neighbours, NEIGHBOUR_COLUMNS),
        "metadata": _meta_frame(merged_meta),
    }
    with atomic_file(target) as tmp:
        shutil.copyfile(target, tmp)
        for name, frame in layers.items():
            if frame is not None:
                _write_layer(frame, tmp, name, replace=True)
    return target


def _existing_gpkg(directory: str | os.PathLike) -> Path:
    """The index file of a directory (or a .gpkg path itself); InputError when there is none."""
    path = Path(directory)
    if path.suffix != ".gpkg":
        path = index_path(path)
    if not path.is_file():
        raise InputError(path, "no index here (run `geotiles cut` first)")
    return path


def read_index_meta(path: str | os.PathLike) -> dict:
    """Only the ``metadata`` layer of an index (a directory or its .gpkg)."""
    path = _existing_gpkg(path)
    rows = _read_layer(path, "metadata", spatial=False)
    return {k: json.loads(v) for k, v in zip(rows["key"], rows["value"])}


def read_locations(directory: str | os.PathLike) -> gpd.GeoDataFrame:
    """Only the ``locations`` layer: what a command about places (neighbours) needs, without
    reading every tile of a large index."""
    path = _existing_gpkg(directory)
    try:
        frame = _read_layer(path, "locations", spatial=True)
    except Exception as exc:  # pyogrio raises its own DataSourceError subclasses
        raise InputError(path, f"not a readable GeoPackage ({exc})") from exc
    return gpd.GeoDataFrame(_conform(frame, LOCATION_COLUMNS), geometry="geometry", crs=CRS)


def read_index(directory: str | os.PathLike) -> Index:
    """Read ``directory/index.gpkg`` (or a .gpkg path) into an :class:`Index`."""
    path = _existing_gpkg(directory)
    try:
        names = {row[0] for row in pyogrio.list_layers(path)}
    except Exception as exc:  # pyogrio raises its own DataSourceError subclasses
        raise InputError(path, f"not a readable GeoPackage ({exc})") from exc
    missing = {"locations", "tiles", "metadata"} - names
    if missing:
        raise InputError(path, f"index lacks the layer(s) {', '.join(sorted(missing))}")
    locations = _conform(_read_layer(path, "locations", spatial=True), LOCATION_COLUMNS)
    tiles = _conform(_read_layer(path, "tiles", spatial=True), TILE_COLUMNS)
    neighbours = None
    if "neighbours" in names:
        neighbours = _conform(_read_layer(path, "neighbours", spatial=False), NEIGHBOUR_COLUMNS)
    meta = read_index_meta(path)
    return Index(
        root=path.parent.resolve(),
        locations=gpd.GeoDataFrame(locations, geometry="geometry", crs=CRS),
        tiles=gpd.GeoDataFrame(tiles, geometry="geometry", crs=CRS),
        neighbours=neighbours,
        meta=meta,
    )
