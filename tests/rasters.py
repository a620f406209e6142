"""Tiny georeferenced rasters for tests, generated in code (fixed seed, valid transforms)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rasterio
from pyproj import Transformer
from rasterio.transform import from_origin

# The shared data folder, found by the region catalogue; named here too for the tests that take
# their rasters from this module.
from benchmarks.regions import SHARED_DATA as SHARED_DATA


def write_raster(path, data, crs, transform, nodata=None, colorinterp=None, **profile):
    data = np.asarray(data)
    if data.ndim == 2:
        data = data[None]
    with rasterio.open(
        path, "w", driver="GTiff", width=data.shape[2], height=data.shape[1], count=data.shape[0],
        dtype=data.dtype, crs=crs, transform=transform, nodata=nodata, **profile,
    ) as dst:
        dst.write(data)
        if colorinterp is not None:
            dst.colorinterp = colorinterp
    return Path(path)


def position_raster(path, crs, lon0, lat0, extent_m, res_m, ground_units=1.0):
    """An RGB raster whose pixels encode their own position: R, G = column, row (mod 256), B noise.

    ``ground_units`` is how many CRS units one ground metre is at the centre (1/cos(lat) for
    EPSG:3857, degrees per metre for a geographic CRS), so the raster spans ``extent_m`` on the
    ground whatever its CRS.
    """
    to_crs = Transformer.from_crs("EPSG:4326", crs, always_xy=True)
    cx, cy = to_crs.transform(lon0, lat0)
    n = int(round(extent_m / res_m))
    res = res_m * ground_units
    transform = from_origin(cx - n * res / 2, cy + n * res / 2, res, res)
    cols, rows = np.meshgrid(np.arange(n), np.arange(n))
    rng = np.random.default_rng(0)
    data = np.stack([cols % 256, rows % 256, rng.integers(0, 256, (n, n))]).astype(np.uint8)
    return write_raster(path, data, crs, transform)
