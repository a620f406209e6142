"""Position fixes written for the tools a UAV operator uses: CSV, GeoJSON, GPX or a GeoPackage.

The format is the output's suffix. Every format carries each image's confidence and the stage of
its fix (:func:`g2cl.search.calibration.fix_stages`: ``registered``, a position registered
against a tile by ``--register``; ``retrieval``, a retrieved tile's centre the calibration calls
confident; ``none``, no fix). Points are WGS84 lon/lat at the fix; an image of stage ``none``
keeps its row with an empty geometry (CSV: empty ``fix_lon, fix_lat``; ``lon, lat`` stay the
retrieval's guess). GPX holds waypoints, one per fix (an image without one has no waypoint):
``name`` is the image's file name, ``desc`` says the stage and confidence, and the other columns
ride in GDAL's GPX extensions (``ogr:confidence`` ...), with the photo's EXIF time as ``time``
where it has one. Files are written under a temporary name and renamed when complete.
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
    """The table as WGS84 points at each fix (``fix_lon, fix_lat``); an empty geometry where
    there is none."""
    import geopandas as gpd
    from shapely.geometry import Point

    geometry = [Point(x, y) if stage != "none" else None
                for x, y, stage in zip(table["fix_lon"], table["fix_lat"], table["stage"])]
    return gpd.GeoDataFrame(table.copy(), geometry=geometry, crs=WGS84)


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
            fixed = (table["stage"] != "none").to_numpy()
            rows = table[fixed]
            waypoints = gpd.GeoDataFrame({
                "name": [Path(p).name for p in rows["image"]],
                "desc": [f"{stage} fix, confidence {c:.3f}"
                         for stage, c in zip(rows["stage"], rows["confidence"])],
                **({"time": pd.to_datetime(rows["time"].replace("", None), format="ISO8601")}
                   if "time" in rows else {}),
                **{column: rows[column].to_numpy() for column in GPX_COLUMNS if column in rows},
            }, geometry=points.geometry[fixed].to_numpy(), crs=WGS84)
            pyogrio.write_dataframe(waypoints, temporary, driver="GPX", layer="waypoints",
                                    geometry_type="Point",
                                    dataset_options={"GPX_USE_EXTENSIONS": "YES"})
        else:  # the type said: a file of "none" rows alone has no geometry to tell it
            driver = "GeoJSON" if suffix == ".geojson" else "GPKG"
            pyogrio.write_dataframe(points, temporary, driver=driver, layer=FIXES_LAYER,
                                    geometry_type="Point")
