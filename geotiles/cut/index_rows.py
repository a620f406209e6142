"""What a cut records of its tiles: one :class:`TileRow` per kept tile, the tiles' paths, their
world files, and the index written from the rows."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import NamedTuple
from xml.sax.saxutils import escape

import numpy as np

from .. import __version__
from .plan import Plan


class TileRow(NamedTuple):
    """One kept tile: its location (flat index into the plan's grid), its input (index into the
    plan's sources), its scale and the share of it that was off the valid data. Rows sort in
    that order, the order of the index."""

    location: int
    source: int
    scale: int
    invalid_fraction: float


def tile_path(epoch: str, scale: int, location_id: str, image_format: str) -> str:
    return f"satellite/{epoch}/s{scale}/{location_id}.{image_format}"


def world_file_suffix(image_format: str) -> str:
    """GDAL's world-file name for an image: first and last letters of its suffix, then 'w'."""
    return f".{image_format[0]}{image_format[-1]}w"


def write_world_files(plan: Plan, kept: list[TileRow], staging: Path) -> None:
    """Beside each tile, the world file of its north-up square in the grid's ground CRS and a
    GDAL ``.aux.xml`` holding that CRS, so GDAL and QGIS open the tile georeferenced.

    A tile covers ``[x - half, x + half] x [y - half, y + half]`` of the ground CRS with square
    pixels; a world file names the centre of the upper-left pixel.
    """
    options, grid = plan.options, plan.grid
    aux = f'<PAMDataset>\n  <SRS dataAxisToSRSAxisMapping="1,2">{escape(grid.crs_wkt)}</SRS>\n</PAMDataset>\n'
    ids = grid.location_ids(np.array([row.location for row in kept]))
    for row, location_id in zip(kept, ids):
        x, y = grid.xy(row.location)
        half = options.footprint_m(row.scale) / 2
        gsd = 2 * half / options.tile_px
        image = staging / tile_path(plan.sources[row.source].source.epoch, row.scale, location_id,
                                    options.image_format)
        lines = [gsd, 0.0, 0.0, -gsd, float(x) - half + gsd / 2, float(y) + half - gsd / 2]
        image.with_suffix(world_file_suffix(options.image_format)).write_text(
            "".join(f"{value:.10f}\n" for value in lines))
        image.with_name(image.name + ".aux.xml").write_text(aux)


def cut_meta(plan: Plan) -> dict:
    """The index's ``metadata`` of a cut: how it was made, from what."""
    grid = plan.grid
    return {
        "geotiles_version": __version__,
        "made_by": "geotiles cut",
        "ground_crs": grid.crs_wkt,
        "grid": {"origin_x": grid.origin_x, "origin_y": grid.origin_y, "spacing": grid.spacing,
                 "rows": grid.rows, "cols": grid.cols},
        "options": asdict(plan.options),
        "inputs": [
            {"path": str(p.source.path.resolve()), "epoch": p.source.epoch, "bands": list(p.source.bands),
             "scaling": [p.source.scaling.low, p.source.scaling.high], "ground_res_m": p.ground_res_m}
            for p in plan.sources
        ],
    }


def write_cut_index(plan: Plan, kept: list[TileRow], staging: Path) -> None:
    """``staging/index.gpkg`` of the sorted ``kept`` rows."""
    # Imported here: the worker processes, which import this package, need none of geopandas
    # (0.5 s and 150 MB each).
    import pandas as pd
    import shapely

    from ..index import make_locations, make_tiles, write_index

    options, grid = plan.options, plan.grid
    flat = np.array([row.location for row in kept])
    source_index = np.array([row.source for row in kept])
    scale = np.array([row.scale for row in kept])
    x, y = grid.xy(flat)
    ids = grid.location_ids(flat)
    lon, lat = grid.lonlat(x, y)
    half = np.array([options.footprint_m(s) / 2 for s in range(options.scales)])[scale]
    corner_x = np.stack([x - half, x + half, x + half, x - half], axis=1)
    corner_y = np.stack([y + half, y + half, y - half, y - half], axis=1)
    corner_lon, corner_lat = grid.lonlat(corner_x, corner_y)
    epochs = [plan.sources[i].source.epoch for i in source_index]
    scales = scale.tolist()
    # Column by column, footprints in one call: a dict and a Polygon per tile took 1.2 s of
    # the 2 s that indexing 26,543 tiles did.
    frame = pd.DataFrame({
        "tile_id": [f"{i}_s{s}_{e}" for i, s, e in zip(ids, scales, epochs)],
        "location_id": ids,
        "platform": "satellite",
        "scale": scales,
        "epoch": epochs,
        "gsd_m": 2 * half / options.tile_px,
        "lon": lon,
        "lat": lat,
        "nodata_fraction": [row.invalid_fraction for row in kept],
        "location": [tile_path(e, s, i, options.image_format) for i, s, e in zip(ids, scales, epochs)],
    })
    footprints = shapely.polygons(np.stack([corner_lon, corner_lat], axis=-1))
    _, first = np.unique(flat, return_index=True)
    locations = make_locations([ids[i] for i in first], lon[first], lat[first])
    write_index(staging, locations, make_tiles(frame, footprints), cut_meta(plan))
