"""Results a person can look at: the results GeoPackage for a GIS, PNG plots, and safe writing.

Every output is written under a temporary name beside its target and renamed into place only
when all of a command's outputs are complete, so an interrupted run leaves the previous results
(or nothing) rather than a mix of old and half-written files.
"""

from __future__ import annotations

import os

import geopandas as gpd
import pandas as pd
import pyogrio
from shapely.geometry import LineString

from geotiles.index import CRS

RESULT_LAYERS = ("queries", "predictions", "errors", "gallery")
# Columns of the predictions table that :func:`results_layers` turns into layers.
PREDICTION_COLUMNS = (
    "query_id", "location_id", "altitude_m", "true_lon", "true_lat", "lon", "lat",
    "top1_tile_id", "top1_location_id", "top1_lon", "top1_lat", "error_m", "top1_error_m",
    "true_rank", "confidence",
)


def results_layers(predictions: pd.DataFrame,
                   gallery: gpd.GeoDataFrame) -> dict[str, gpd.GeoDataFrame]:
    """The four layers of ``results.gpkg`` from a predictions table and the gallery tiles.

    ``predictions`` holds :data:`PREDICTION_COLUMNS`: the true position (``true_lon``,
    ``true_lat``), the estimate (``lon``, ``lat``) and its error, the top-1 image, the 1-based
    rank of the true location's first image (``true_rank``, empty when the gallery has none)
    and the confidence. ``gallery`` is the gallery's rows of the index's ``tiles`` layer.
    """
    lacking = [c for c in PREDICTION_COLUMNS if c not in predictions.columns]
    if lacking:
        raise ValueError(f"the predictions table lacks the column(s) {', '.join(lacking)}")
    true_points = gpd.points_from_xy(predictions["true_lon"], predictions["true_lat"])
    estimates = gpd.points_from_xy(predictions["lon"], predictions["lat"])
    queries = predictions[["query_id", "location_id", "altitude_m", "true_lon", "true_lat"]]
    queries = queries.rename(columns={"true_lon": "lon", "true_lat": "lat"})
    estimate_columns = ["query_id", "location_id", "lon", "lat", "error_m", "top1_error_m",
                        "true_rank", "confidence", "top1_tile_id", "top1_location_id",
                        "top1_lon", "top1_lat"]
    lines = [LineString([(a.x, a.y), (b.x, b.y)]) for a, b in zip(true_points, estimates)]
    gallery_columns = ["tile_id", "location_id", "scale", "epoch", "lon", "lat", "location"]
    return {
        "queries": gpd.GeoDataFrame(queries.reset_index(drop=True), geometry=true_points, crs=CRS),
        "predictions": gpd.GeoDataFrame(predictions[estimate_columns].reset_index(drop=True),
                                        geometry=estimates, crs=CRS),
        "errors": gpd.GeoDataFrame(
            predictions[["query_id", "location_id", "error_m"]].reset_index(drop=True),
            geometry=lines, crs=CRS),
        "gallery": gpd.GeoDataFrame(gallery[gallery_columns].reset_index(drop=True),
                                    geometry=list(gallery.geometry), crs=CRS),
    }


def write_results_gpkg(layers: dict[str, gpd.GeoDataFrame], path: str | os.PathLike) -> None:
    for name in RESULT_LAYERS:
        pyogrio.write_dataframe(layers[name], path, layer=name, driver="GPKG")
    write_layer_styles(path, LAYER_STYLES)


# QGIS draws a layer with the default style that the GeoPackage's ``layer_styles`` table holds
# for it: one symbol each (kind, RGBA fill or line colour, size or width in mm). A style may
# name a layer that a run does not write (``registered`` comes with --register).
LAYER_STYLES = {
    "queries": ("marker", "35,139,69,255", 2.2),  # the truth: green
    "predictions": ("marker", "227,26,28,255", 2.2),  # the estimate: red
    "registered": ("marker", "31,120,180,255", 2.2),  # a registered fix: blue
    "errors": ("line", "227,26,28,180", 0.4),  # truth -> estimate
    "gallery": ("fill", "120,120,120,255", 0.2),  # tile footprints, outline only
}
_SYMBOL_LAYER = {"marker": "SimpleMarker", "line": "SimpleLine", "fill": "SimpleFill"}


def style_qml(kind: str, colour: str, size: float) -> str:
    """A QGIS style document (QML) with one simple symbol."""
    options = {
        "marker": {"name": "circle", "color": colour, "size": size,
                   "outline_color": "255,255,255,255", "outline_width": 0.2},
        "line": {"line_color": colour, "line_width": size},
        "fill": {"style": "no", "color": "0,0,0,0", "outline_color": colour,
                 "outline_width": size},
    }[kind]
    values = "".join(f'<Option type="QString" name="{k}" value="{v}"/>' for k, v in options.items())
    return ("<!DOCTYPE qgis PUBLIC 'http://mrcc.com/qgis.dtd' 'SYSTEM'>"
            '<qgis version="3.28" styleCategories="Symbology"><renderer-v2 type="singleSymbol" '
            'symbollevels="0" enableorderby="0" forceraster="0"><symbols>'
            f'<symbol type="{kind}" name="0" alpha="1" clip_to_extent="1" force_rhr="0">'
            f'<layer class="{_SYMBOL_LAYER[kind]}" enabled="1" pass="0" locked="0">'
            f'<Option type="Map">{values}</Option></layer></symbol></symbols></renderer-v2></qgis>')


def write_layer_styles(path: str | os.PathLike, styles: dict) -> None:
    """The ``layer_styles`` table QGIS reads from a GeoPackage, one default style a layer."""
    names = list(styles)
    table = pd.DataFrame({
        "f_table_catalog": "", "f_table_schema": "", "f_table_name": names,
        "f_geometry_column": "geom", "styleName": names,
        "styleQML": [style_qml(*styles[name]) for name in names], "styleSLD": "",
        "useAsDefault": True, "description": "g2cl default", "owner": "", "ui": "",
        "update_time": pd.Timestamp("2000-01-01"),  # fixed: same inputs, same bytes
    })
    pyogrio.write_dataframe(table, path, layer="layer_styles", driver="GPKG",
                            layer_options={"FID": "id"})
