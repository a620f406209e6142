"""The index's schema: its file, its layers' columns and types, and the in-memory form of an
index (:class:`Index`). What the layers hold is described in :mod:`geotiles.index`."""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import geopandas as gpd
import numpy as np
import pandas as pd
import pyarrow as pa
from numpy.typing import ArrayLike

from ..errors import InputError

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


def reported_heading(tiles: pd.DataFrame) -> np.ndarray:
    """The heading (F,) that each view's metadata reports, the prior a user of the views has:
    ``compass_deg`` where a simulated compass lied (:mod:`geotiles.compass`), else
    ``heading_deg`` (a true compass, or a photo's own metadata). NaN: not known."""
    heading = tiles["heading_deg"].to_numpy(np.float64, na_value=np.nan)
    if "compass_deg" not in tiles.columns:
        return heading
    compass = tiles["compass_deg"].to_numpy(np.float64, na_value=np.nan)
    return np.where(np.isfinite(compass), compass, heading)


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


def make_locations(location_ids: Iterable[str], lon: ArrayLike, lat: ArrayLike,
                   split: Iterable[str] | None = None) -> gpd.GeoDataFrame:
    frame = pd.DataFrame({"location_id": list(location_ids), "lon": lon, "lat": lat})
    frame["split"] = "" if split is None else list(split)
    return gpd.GeoDataFrame(frame, geometry=gpd.points_from_xy(frame.lon, frame.lat), crs=CRS)


def make_tiles(records: list[dict] | pd.DataFrame, geometry: Iterable | np.ndarray | gpd.GeoSeries) -> gpd.GeoDataFrame:
    frame = _conform(pd.DataFrame(records), TILE_COLUMNS)
    if not isinstance(geometry, (np.ndarray, gpd.GeoSeries)):
        geometry = list(geometry)
    return gpd.GeoDataFrame(frame, geometry=geometry, crs=CRS)

