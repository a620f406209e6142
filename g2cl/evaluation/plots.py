"""Plots a person can look at: the error map over the satellite tiles, the error CDF, Recall@K."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

import geopandas as gpd
import numpy as np
import pandas as pd

from geotiles.geodesy import local_metres
from geotiles.ownership import special_kind

if TYPE_CHECKING:  # matplotlib loads only where a plot is drawn
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure


def new_figure() -> tuple[ModuleType, Figure, Axes]:
    # Imported here: matplotlib is slow to import and only the plotting commands need it, and
    # the Agg backend works without a display (CI, servers).
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt, *plt.subplots(figsize=(7, 5), dpi=120)


# The error map's backdrop: this many pixels across, whatever the region's size (cheap to build).
BACKDROP_PX = 1000


def plot_error_map(path: str | os.PathLike, predictions: pd.DataFrame, gallery: gpd.GeoDataFrame,
                   image_path: Callable[[str], Path] | None = None, margin_m: float = 30.0) -> None:
    """Each query's true position and its top-1 estimate (the best tile's centre: what
    `g2cl localise` gives by default, the better estimate in our evaluations), joined by a line
    coloured by the error, over the satellite imagery, with a scale bar in metres.

    The imagery is the gallery's tiles of the smallest scale and first epoch, read through
    ``image_path`` (``Index.image_path``); without it, or where no tile image lies, the tiles'
    outlines stand in.
    """
    from matplotlib.collections import LineCollection
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    plt, figure, axes = new_figure()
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
        if special_kind(image_path(location)) is not None:  # a FIFO would block the open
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


def plot_error_cdf(path: str | os.PathLike, errors_m: dict[str, np.ndarray],
                   marks_m: Iterable[float] = (5, 10, 20, 50)) -> None:
    """Share of queries localised within x metres, one curve per estimate."""
    plt, figure, axes = new_figure()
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


def plot_recall_curve(path: str | os.PathLike, recall: dict[int, float]) -> None:
    plt, figure, axes = new_figure()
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
