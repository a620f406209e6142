"""Position fixes written for the tools a UAV operator uses: CSV, GeoJSON, GPX or a GeoPackage.

The format is the output's suffix. Every format carries each fix's confidence and the stage that
gave it (``retrieval``: the centre of a retrieved tile; ``registered``: a position registered
against the tile by ``--register``). Points are
WGS84 lon/lat. GPX holds waypoints, one per image: ``name`` is the image's file name, ``desc``
says the stage and confidence, and the other columns ride in GDAL's GPX extensions
(``ogr:confidence`` ...). Files are written under a temporary name and renamed when complete.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import pandas as pd

from geotiles.errors import InputError
from geotiles.outputs import staged_files

from ..evaluation.tables import write_csv

if TYPE_CHECKING:  # GIS formats only: a CSV of fixes needs neither geopandas nor GDAL
    import geopandas as gpd

WGS84 = "EPSG:4326"  # geotiles.index.CRS, named here to keep the index reader unloaded
FIX_SUFFIXES = (".csv", ".geojson", ".gpx", ".gpkg")
FIXES_LAYER = "fixes"
GPX_COLUMNS = ("confidence", "stage", "top1_tile_id", "location_1", "score_1", "heading_deg",
               "gps_lon", "gps_lat", "error_m")


def check_fix_suffix(path: str | os.PathLike) -> str:
    suffix = Path(path).suffix.lower()
    if suffix not in FIX_SUFFIXES:
        raise InputError(path, f"unknown output format {suffix or '(no suffix)'}; name it "
                               f"{', '.join('*' + s for s in FIX_SUFFIXES)}")
    return suffix


def fix_points(table: pd.DataFrame) -> gpd.GeoDataFrame:
    """The table as WGS84 points at each fix: the registered position where the image
    registered (``localise --register``), else the retrieval estimate."""
    import geopandas as gpd

    lon, lat = ("fix_lon", "fix_lat") if "fix_lon" in table else ("lon", "lat")
    return gpd.GeoDataFrame(table.copy(), geometry=gpd.points_from_xy(table[lon], table[lat]),
                            crs=WGS84)


def write_fixes(table: pd.DataFrame, out: str | os.PathLike) -> None:
    """Write the localise table to ``out`` in the format its suffix names."""
    out = Path(out)
    suffix = check_fix_suffix(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with staged_files(out.parent) as stage:
        temporary = stage(out.name)
        if suffix == ".csv":
            write_csv(table, temporary)
            return
        import geopandas as gpd
        import pyogrio

        points = fix_points(table)
        if suffix == ".gpx":
            waypoints = gpd.GeoDataFrame({
                "name": [Path(p).name for p in table["image"]],
                "desc": [f"{stage} fix, confidence {c:.3f}"
                         for stage, c in zip(table["stage"], table["confidence"])],
                **{column: table[column].to_numpy() for column in GPX_COLUMNS if column in table},
            }, geometry=points.geometry, crs=WGS84)
            pyogrio.write_dataframe(waypoints, temporary, driver="GPX", layer="waypoints",
                                    dataset_options={"GPX_USE_EXTENSIONS": "YES"})
        else:
            driver = "GeoJSON" if suffix == ".geojson" else "GPKG"
            pyogrio.write_dataframe(points, temporary, driver=driver, layer=FIXES_LAYER)
