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


# The error map's backdrop: this many pixels across, whatever the region's size (cheap to build).
BACKDROP_PX = 1000


def plot_error_map(path, predictions: pd.DataFrame, gallery: gpd.GeoDataFrame,
                   image_path=None, margin_m: float = 30.0) -> None:
    """Each query's true position and its top-1 estimate (the best tile's centre: what
    `g2cl localise` gives by default, the better estimate in our evaluations), joined by a line
    coloured by the error, over the satellite imagery, with a scale bar in metres.

    The imagery is the gallery's tiles of the smallest scale and first epoch, read through
    ``image_path`` (``Index.image_path``); without it, or where no tile image lies, the tiles'
    outlines stand in.
    """
    from matplotlib.collections import LineCollection
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    plt, figure, axes = _figure()
    try:
        true = predictions[["true_lon", "true_lat"]].to_numpy(float)
        estimate = predictions[["top1_lon", "top1_lat"]].to_numpy(float)
        shown = np.isfinite(true).all(axis=1) & np.isfinite(estimate).all(axis=1)
        true, estimate = true[shown], estimate[shown]
        errors = predictions["top1_error_m"].to_numpy(float)[shown]
        origin = tuple(np.concatenate([true, estimate]).mean(axis=0))
        segments = np.stack([local_metres(true, origin), local_metres(estimate, origin)], axis=1)
        points = segments.reshape(-1, 2)
        low, high = points.min(axis=0) - margin_m, points.max(axis=0) + margin_m
        tiles = _backdrop_tiles(gallery, origin, low, high)
        backdrop = None if image_path is None else _tile_mosaic(tiles, image_path, low, high)
        if backdrop is not None:
            axes.imshow(backdrop, extent=(low[0], high[0], low[1], high[1]), origin="upper",
                        interpolation="bilinear")
        else:
            for x0, y0, x1, y1 in tiles["rect"]:
                axes.plot([x0, x1, x1, x0, x0], [y0, y0, y1, y1, y0], color="0.8", linewidth=0.4)
        lines = LineCollection(segments, array=errors, cmap="plasma", linewidths=1.3)
        axes.add_collection(lines)
        axes.scatter(segments[:, 0, 0], segments[:, 0, 1], s=14, c="lime", edgecolors="black",
                     linewidths=0.4, label="true position", zorder=3)
        axes.scatter(segments[:, 1, 0], segments[:, 1, 1], s=18, c="red", marker="x",
                     linewidths=1.0, label="top-1 estimate", zorder=3)
        figure.colorbar(lines, ax=axes, label="top-1 localisation error (m)")
        bar_m = _round_length(0.2 * (high[0] - low[0]))
        scale_bar = AnchoredSizeBar(axes.transData, bar_m, f"{bar_m:g} m", "lower left", pad=0.3,
                                    color="black", frameon=True,
                                    size_vertical=0.01 * (high[1] - low[1]))
        scale_bar.patch.set_alpha(0.7)  # readable over any imagery
        axes.add_artist(scale_bar)
        axes.set_xlim(low[0], high[0])
        axes.set_ylim(low[1], high[1])
        axes.set_aspect("equal")
        axes.set_xlabel(f"east of {origin[0]:.6f}, {origin[1]:.6f} (m)")
        axes.set_ylabel("north (m)")
        axes.set_title(f"Top-1 localisation errors, {len(errors)} queries "
                       f"(median {np.median(errors) if len(errors) else float('nan'):.1f} m)")
        axes.legend(loc="upper right", fontsize="small", framealpha=0.8)
        figure.tight_layout()
        figure.savefig(path, format="png")
    finally:
        plt.close(figure)


def _round_length(metres: float) -> float:
    """The largest 1, 2 or 5 times a power of ten that is at most ``metres``."""
    power = 10.0 ** np.floor(np.log10(metres))
    return max(step * power for step in (1, 2, 5) if step * power <= metres)


def _backdrop_tiles(gallery: gpd.GeoDataFrame, origin, low, high) -> pd.DataFrame:
    """The gallery's tiles of the smallest scale and first epoch that reach into the map, each
    with its footprint as (west, south, east, north) metres from ``origin``."""
    tiles = gallery
    if "scale" in tiles and tiles["scale"].notna().any():
        tiles = tiles[tiles["scale"] == tiles["scale"].min()]
    if "epoch" in tiles and len(tiles):
        tiles = tiles[tiles["epoch"] == sorted(tiles["epoch"].astype(str).unique())[0]]
    bounds = tiles.geometry.bounds.to_numpy(float)
    corners = local_metres(bounds[:, :2], origin), local_metres(bounds[:, 2:], origin)
    rects = np.concatenate(corners, axis=1)
    inside = ((rects[:, 2] > low[0]) & (rects[:, 0] < high[0])
              & (rects[:, 3] > low[1]) & (rects[:, 1] < high[1]))
    return pd.DataFrame({"location": tiles["location"].to_numpy()[inside],
                         "rect": list(map(tuple, rects[inside]))})


def _tile_mosaic(tiles: pd.DataFrame, image_path, low, high) -> np.ndarray | None:
    """An RGBA picture of the map's extent pasted from the tile images (transparent where no
    tile lies), BACKDROP_PX across; None when no tile image could be read."""
    from PIL import Image

    metres_per_px = max(high - low) / BACKDROP_PX
    shape = (max(1, round((high[1] - low[1]) / metres_per_px)),
             max(1, round((high[0] - low[0]) / metres_per_px)))
    canvas = np.zeros((*shape, 4), np.uint8)
    for location, (x0, y0, x1, y1) in zip(tiles["location"], tiles["rect"]):
        col0, col1 = round((x0 - low[0]) / metres_per_px), round((x1 - low[0]) / metres_per_px)
        row0, row1 = round((high[1] - y1) / metres_per_px), round((high[1] - y0) / metres_per_px)
        if col1 - col0 < 1 or row1 - row0 < 1:
            continue
        try:
            with Image.open(image_path(location)) as image:
                image.draft("RGB", (col1 - col0, row1 - row0))  # JPEG: decode at a reduced size
                pixels = np.asarray(image.convert("RGB").resize((col1 - col0, row1 - row0),
                                                                Image.BILINEAR))
        except OSError:  # a missing or damaged tile leaves a hole in the picture, not the run
            continue
        rows = slice(max(row0, 0), min(row1, shape[0]))
        cols = slice(max(col0, 0), min(col1, shape[1]))
        canvas[rows, cols, :3] = pixels[rows.start - row0:rows.stop - row0,
                                        cols.start - col0:cols.stop - col0]
        canvas[rows, cols, 3] = 255
    return canvas if canvas[..., 3].any() else None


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
