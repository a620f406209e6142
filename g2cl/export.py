"""Results a person can look at: the results GeoPackage for a GIS, PNG plots, and safe writing.

Every output is written under a temporary name beside its target and renamed into place only
when all of a command's outputs are complete, so an interrupted run leaves the previous results
(or nothing) rather than a mix of old and half-written files.
"""

from __future__ import annotations

import json
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path

import geopandas as gpd
import numpy as np
import pandas as pd
import pyogrio
from shapely.geometry import LineString

from geotiles.geodesy import local_metres
from geotiles.index import CRS
from geotiles.outputs import file_mode

RESULT_LAYERS = ("queries", "predictions", "errors", "gallery")

# Columns of the predictions table that :func:`results_layers` turns into layers.
PREDICTION_COLUMNS = (
    "query_id", "location_id", "altitude_m", "true_lon", "true_lat", "lon", "lat",
    "top1_tile_id", "top1_location_id", "top1_lon", "top1_lat", "error_m", "top1_error_m",
    "true_rank", "confidence",
)


@contextmanager
def staged_outputs(directory: str | os.PathLike):
    """Yield ``stage(name) -> Path``: a temporary path in ``directory`` for the output ``name``.

    On a clean exit the staged files are renamed to their names in the order they were staged
    (so the file that marks a complete run, staged last, appears last); on an exception they
    are deleted and no target is touched.
    """
    directory = Path(directory)
    staged: list[tuple[Path, Path]] = []

    def stage(name: str) -> Path:
        target = directory / name
        fd, temporary = tempfile.mkstemp(prefix=f".{target.stem}-",
                                         suffix=f".partial{target.suffix}", dir=directory)
        os.close(fd)
        # Some writers (GDAL's GeoPackage driver) refuse to open an existing empty file.
        os.unlink(temporary)
        staged.append((Path(temporary), target))
        return Path(temporary)

    try:
        yield stage
        for temporary, target in staged:
            os.chmod(temporary, file_mode())  # mkstemp's 0600 is not what the user expects
            os.replace(temporary, target)
    finally:
        for temporary, _ in staged:
            if temporary.exists():
                temporary.unlink()


def write_csv(frame: pd.DataFrame, path: str | os.PathLike) -> None:
    # pandas writes floats at round-trip precision, so every score and coordinate reads back
    # bit for bit and metrics recomputed from the file equal the ones computed in memory.
    frame.to_csv(path, index=False)


def write_json(data: dict, path: str | os.PathLike) -> None:
    Path(path).write_text(json.dumps(data, indent=2, sort_keys=False, allow_nan=False) + "\n")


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


def _figure():
    # Imported here: matplotlib is slow to import and only the plotting commands need it, and
    # the Agg backend works without a display (CI, servers).
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt, *plt.subplots(figsize=(7, 5), dpi=120)


def plot_error_map(path, predictions: pd.DataFrame, gallery_lonlat: np.ndarray) -> None:
    """Lines from each true position to its estimate, coloured by error, over the gallery."""
    from matplotlib.collections import LineCollection

    plt, figure, axes = _figure()
    try:
        true = predictions[["true_lon", "true_lat"]].to_numpy(float)
        origin = tuple(np.mean(np.concatenate([true, gallery_lonlat]), axis=0))
        gallery = local_metres(gallery_lonlat, origin)
        segments = np.stack([local_metres(true, origin),
                             local_metres(predictions[["lon", "lat"]].to_numpy(float), origin)],
                            axis=1)
        axes.scatter(gallery[:, 0], gallery[:, 1], s=4, c="0.8", label="gallery tile centre")
        lines = LineCollection(segments, array=predictions["error_m"].to_numpy(float),
                               cmap="viridis", linewidths=1.2)
        axes.add_collection(lines)
        axes.scatter(segments[:, 0, 0], segments[:, 0, 1], s=8, c="black", label="true position")
        figure.colorbar(lines, ax=axes, label="localisation error (m)")
        axes.set_aspect("equal")
        axes.autoscale_view()
        axes.set_xlabel(f"east of {origin[0]:.6f}, {origin[1]:.6f} (m)")
        axes.set_ylabel("north (m)")
        axes.set_title("Localisation errors: true position to estimate")
        axes.legend(loc="best", fontsize="small")
        figure.tight_layout()
        figure.savefig(path, format="png")
    finally:
        plt.close(figure)


def plot_error_cdf(path, errors_m: dict[str, np.ndarray], marks_m=(5, 10, 20, 50)) -> None:
    """Share of queries localised within x metres, one curve per estimate."""
    plt, figure, axes = _figure()
    try:
        for label, errors in errors_m.items():
            ordered = np.concatenate([[0.0], np.sort(np.asarray(errors, dtype=float))])
            share = np.arange(len(ordered)) / max(len(ordered) - 1, 1)
            axes.step(ordered, share, where="post", label=label)
        for mark in marks_m:
            axes.axvline(mark, color="0.7", linestyle=":", linewidth=0.8)
        axes.set_xlabel("localisation error (m)")
        axes.set_ylabel("share of queries")
        axes.set_ylim(0, 1.02)
        axes.set_title("Localisation error CDF")
        axes.legend(loc="lower right")
        figure.tight_layout()
        figure.savefig(path, format="png")
    finally:
        plt.close(figure)


def plot_recall_curve(path, recall: dict[int, float]) -> None:
    plt, figure, axes = _figure()
    try:
        ks = sorted(recall)
        axes.step(ks, [recall[k] for k in ks], where="post")
        axes.set_xscale("log")
        ticks = [k for k in (1, 5, 10, 20, 50, 100, 200, 500, 1000) if k <= ks[-1]]
        axes.set_xticks(ticks, [str(k) for k in ticks])
        axes.minorticks_off()
        axes.set_xlabel("K")
        axes.set_ylabel("Recall@K")
        axes.set_ylim(0, 1.02)
        axes.set_title("Recall@K")
        axes.grid(True, which="both", color="0.9")
        figure.tight_layout()
        figure.savefig(path, format="png")
    finally:
        plt.close(figure)
