"""What `g2cl track` writes: the per-frame table, the tracks for a GIS and for flight tools, a map.

- ``track.csv``: one row per frame (:func:`g2cl.position.track.track_sequences`), with `--register`
  also how each frame registered;
- ``track.gpkg``: layer ``frames`` (points at the smoothed position, every column) and layer
  ``tracks`` (a LineString per sequence and estimate: ``raw``, ``filtered``, ``smoothed`` and,
  when known, ``true``);
- ``track.gpx``: the raw, filtered and smoothed tracks of each sequence, named by sequence and
  estimate (pyogrio's GPX driver; each point's ``time`` as :func:`write_gpx` says, ``ele`` the
  height above ground where known, ``desc`` the stage of the estimate: ``none`` marks the
  filter's prediction where nothing supports a fix);
- ``track.png``: the tracks over the gallery's satellite tiles;
- ``metrics.json``, written last: errors per sequence with truth, and how the track was made.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import geopandas as gpd
import numpy as np
import pandas as pd
import pyogrio
from PIL import Image
from shapely.geometry import LineString

from geotiles.geodesy import local_metres
from geotiles.index import CRS
from geotiles.outputs import staged_folder

from ..evaluation.plots import new_figure
from ..evaluation.tables import write_csv, write_json
from ..model.images import check_image_files

if TYPE_CHECKING:
    from ..search.map import SearchMap

TRACK_FILES = {"frames": "track.csv", "gpkg": "track.gpkg", "gpx": "track.gpx",
               "plot": "track.png", "metrics": "metrics.json"}
ESTIMATES = ("raw", "filtered", "smoothed", "true")
_COLOURS = {"raw": "tab:red", "filtered": "tab:orange", "smoothed": "tab:blue", "true": "white"}


def track_layers(frames: pd.DataFrame) -> dict[str, gpd.GeoDataFrame]:
    points = gpd.GeoDataFrame(frames.copy(), crs=CRS, geometry=gpd.points_from_xy(
        frames["smoothed_lon"], frames["smoothed_lat"]))
    lines = []
    for sequence_id, rows in frames.groupby("sequence_id", sort=False):
        for name in ESTIMATES:
            xy = rows[[f"{name}_lon", f"{name}_lat"]].to_numpy(np.float64)
            if np.isfinite(xy).all():
                lines.append({"sequence_id": sequence_id, "estimate": name, "frames": len(xy),
                              "geometry": LineString(xy)})
    return {"frames": points, "tracks": gpd.GeoDataFrame(lines, geometry="geometry", crs=CRS)}


def write_gpx(frames: pd.DataFrame, path: str | os.PathLike) -> None:
    """The raw, filtered and smoothed track of each sequence as GPX tracks named
    ``SEQUENCE ESTIMATE``. Each point's ``time`` is the frame's clock time when every frame has
    one (a photo's EXIF time, local: written without a zone), else its seconds since the first
    frame counted from 1970-01-01T00:00:00Z; ``desc`` says the stage of the estimate (the raw
    one's: ``retrieval`` where the calibration calls it confident) and its confidence."""
    clock = frames["time"].fillna("").astype(str)
    times = (pd.to_datetime(clock, format="ISO8601") if (clock != "").all() else
             pd.Timestamp(0, tz="UTC") + pd.to_timedelta(frames["time_s"], unit="s"))
    stages = {"raw": np.where(frames["confident"], "retrieval", "none"),
              "filtered": frames["filtered_stage"].to_numpy(),
              "smoothed": frames["smoothed_stage"].to_numpy()}
    guesses = {"raw": "the retrieval's guess", "filtered": "the filter's prediction",
               "smoothed": "the filter's prediction"}
    parts = []
    for estimate, stage in stages.items():
        confidence = frames["retrieval_confidence" if estimate == "raw" else
                            f"{estimate}_confidence"].to_numpy()
        desc = [f"t={t:.1f} s, {s} fix, confidence {c:.2f}" if s != "none" else
                f"t={t:.1f} s, no fix ({guesses[estimate]}), confidence {c:.2f}"
                for t, s, c in zip(frames["time_s"], stage, confidence)]
        for sequence_id, rows in frames.groupby("sequence_id", sort=False):
            at = frames.index.get_indexer(rows.index)
            parts.append(gpd.GeoDataFrame({
                "track_fid": len(parts), "track_seg_id": 0,
                "track_name": f"{sequence_id} {estimate}",
                "name": rows["frame_id"].astype(str).to_numpy(), "time": times.iloc[at].to_numpy(),
                "desc": [desc[i] for i in at], "ele": rows["altitude_m"].to_numpy(),
            }, geometry=gpd.points_from_xy(rows[f"{estimate}_lon"], rows[f"{estimate}_lat"]),
                crs=CRS))
    pyogrio.write_dataframe(pd.concat(parts, ignore_index=True), path, layer="track_points",
                            driver="GPX")


def plot_track(path: str | os.PathLike, frames: pd.DataFrame, gallery: gpd.GeoDataFrame,
               root: Path | None, margin_m: float = 30.0) -> None:
    """The estimates of every sequence over the satellite tiles (one scale and epoch) near them:
    their images under ``root``, or their outlines without one (a gallery alone)."""
    plt, figure, axes = new_figure()
    try:
        columns = [c for name in ESTIMATES for c in (f"{name}_lon", f"{name}_lat")]
        everything = frames[columns].to_numpy(np.float64).reshape(-1, 2)
        everything = everything[np.isfinite(everything).all(axis=1)]
        origin = tuple(everything.mean(axis=0))
        local = local_metres(everything, origin)
        low, high = local.min(axis=0) - margin_m, local.max(axis=0) + margin_m
        scale, epoch = gallery["scale"].min(), sorted(gallery["epoch"].unique())[0]
        backdrop = gallery[(gallery["scale"] == scale) & (gallery["epoch"] == epoch)]
        for _, tile in backdrop.iterrows():
            west, south, east, north = tile.geometry.bounds
            (x0, y0), (x1, y1) = local_metres(np.array([[west, south], [east, north]]), origin)
            if x1 < low[0] or x0 > high[0] or y1 < low[1] or y0 > high[1]:
                continue
            if root is None:  # a gallery alone holds no images: its footprints show the map
                axes.plot([x0, x1, x1, x0, x0], [y0, y0, y1, y1, y0], color="0.75",
                          linewidth=0.5)
                continue
            check_image_files([root / tile["location"]])
            with Image.open(root / tile["location"]) as image:
                axes.imshow(np.asarray(image.convert("RGB")), extent=(x0, x1, y0, y1),
                            interpolation="bilinear")
        for _, rows in frames.groupby("sequence_id", sort=False):
            for name in ESTIMATES:
                xy = rows[[f"{name}_lon", f"{name}_lat"]].to_numpy(np.float64)
                if not np.isfinite(xy).all():
                    continue
                xy = local_metres(xy, origin)
                axes.plot(xy[:, 0], xy[:, 1], "-o", color=_COLOURS[name], markersize=2.5,
                          linewidth=1.2 if name != "true" else 2.0, label=name)
        handles, labels = axes.get_legend_handles_labels()
        unique = dict(zip(labels, handles))
        axes.legend(unique.values(), unique.keys(), loc="best", fontsize="small")
        axes.set_xlim(low[0], high[0])
        axes.set_ylim(low[1], high[1])
        axes.set_aspect("equal")
        axes.set_xlabel(f"east of {origin[0]:.6f}, {origin[1]:.6f} (m)")
        axes.set_ylabel("north (m)")
        axes.set_title("Track against truth over the satellite tiles")
        figure.tight_layout()
        figure.savefig(path, format="png")
    finally:
        plt.close(figure)


def write_track(out_dir: str | os.PathLike, frames: pd.DataFrame, metrics: dict,
                search_map: SearchMap) -> dict:
    """Write every output (module notes) of a track over ``search_map`` (the frames and
    metrics of :func:`g2cl.position.track.track_sequences`) into ``out_dir``, metrics.json
    last; returns its content."""
    content = {**metrics, "files": TRACK_FILES}
    root = None if search_map.index is None else Path(search_map.index.root)
    with staged_folder(out_dir, "g2cl track", overwrite=True) as folder:
        stage = folder.joinpath
        write_csv(frames, stage(TRACK_FILES["frames"]))
        gpkg = stage(TRACK_FILES["gpkg"])
        for name, layer in track_layers(frames).items():
            pyogrio.write_dataframe(layer, gpkg, layer=name, driver="GPKG")
        write_gpx(frames, stage(TRACK_FILES["gpx"]))
        plot_track(stage(TRACK_FILES["plot"]), frames, search_map.footprints(), root)
        write_json(content, stage(TRACK_FILES["metrics"]))
    return content
