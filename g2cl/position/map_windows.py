"""Windows of the map raster itself, for registration below the grid.

A gallery tile is a 64-128 px JPEG of a few hundred metres; the raster it was cut from has
more pixels, the ground around the tile and no second JPEG loss. Registration against the map
reads, around each retrieved tile's centre, a window of the raster the tile came from: square
in ground metres (``half_m`` either side, in a transverse Mercator centred on the tile), at the
ground sampling asked for (never finer than the raster's own), through a rasterio windowed
read (GDAL reads only the blocks under the window, or an overview where the file has one, so a
raster of 20,000 px a side is never read whole). Cloud-optimised GeoTIFFs behind GDAL's virtual
file systems (``/vsicurl/...``) are read the same way.

The index records its rasters in its metadata (``inputs``: path, epoch, bands, sample scaling,
ground resolution), one per epoch label, and every tile names its epoch; a gallery copies that
list when it is built. A window's pixels map to lon/lat through the raster's own
georeferencing (its affine transform and CRS, with pyproj), in any CRS.
"""

from __future__ import annotations

import math
import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from geotiles.errors import InputError
from geotiles.geodesy import from_local
from geotiles.raster import SampleScaling

if TYPE_CHECKING:
    from collections.abc import Iterable


@dataclass(frozen=True)
class MapInput:
    """One raster of the map, as the index's metadata records it."""

    path: str
    epoch: str
    bands: tuple[int, ...]
    scaling: SampleScaling  # the cut's own map of raw samples to 0..255


@dataclass(frozen=True, eq=False)
class MapWindow:
    """A north-up window of the map: ``pixels`` (H x W x 3 uint8), ``valid`` (H x W bool, the
    raster's data mask), ``transform`` (window pixel corner coordinates to the raster's CRS,
    a rasterio Affine), ``gsd_m`` (ground metres per window pixel) and ``north_deg`` (where
    true north points in the window, clockwise on screen from straight up: the raster grid's
    convergence at the window's centre)."""

    pixels: np.ndarray
    valid: np.ndarray
    transform: object
    crs_to_lonlat: object
    gsd_m: float
    north_deg: float

    def lonlat(self, point_px: np.ndarray) -> tuple[float, float]:
        """lon/lat of a window pixel (continuous coordinates, origin at the top-left corner)."""
        x, y = self.transform @ (float(point_px[0]), float(point_px[1]))
        lon, lat = self.crs_to_lonlat.transform(x, y)
        return float(lon), float(lat)


def map_inputs(meta: dict, where: str | os.PathLike | None) -> dict[str, MapInput]:
    """The map's rasters by epoch label, from an index's or a gallery's metadata."""
    inputs = meta.get("inputs")
    if not inputs:
        raise InputError(where, "records no map rasters (an index of another tool, or a gallery "
                                "built before galleries kept them): registration against the map "
                                "needs them; rebuild it, or register against the tiles")
    return {entry["epoch"]: MapInput(entry["path"], entry["epoch"], tuple(entry["bands"]),
                                     SampleScaling(*entry.get("scaling", (0.0, 255.0))))
            for entry in inputs}


class MapRasters:
    """The map's rasters, opened when first read and kept open; windows are cached (the
    ``size`` most recently used), since the frames of a flight share their candidates."""

    def __init__(self, inputs: dict[str, MapInput], where: str | os.PathLike | None,
                 size: int = 256):
        self.inputs, self.where, self.size = inputs, where, size
        self._open: dict[str, tuple[object, object, object, float]] = {}
        self._windows: OrderedDict[tuple, MapWindow] = OrderedDict()

    def check(self, epochs: Iterable[str]) -> None:
        """Refuse, before any work, tiles of an epoch without a raster or a raster not there."""
        for epoch in dict.fromkeys(epochs):
            self._input(epoch)

    def _input(self, epoch: str) -> MapInput:
        if epoch not in self.inputs:
            raise InputError(self.where, f"no map raster is recorded for the tiles of epoch "
                                         f"{epoch!r}")
        entry = self.inputs[epoch]
        if not entry.path.startswith("/vsi") and not Path(entry.path).is_file():
            raise InputError(entry.path, f"map raster of epoch {epoch!r} is missing (moved or "
                                         "deleted?): registration against the map reads it")
        return entry

    def _dataset(self, epoch: str):
        if epoch not in self._open:
            import rasterio
            from pyproj import Transformer

            entry = self._input(epoch)
            try:
                dataset = rasterio.open(entry.path)
            except rasterio.errors.RasterioIOError as exc:
                raise InputError(entry.path, f"cannot be read as a map raster ({exc})") from exc
            to_crs = Transformer.from_crs("EPSG:4326", dataset.crs, always_xy=True)
            to_lonlat = Transformer.from_crs(dataset.crs, "EPSG:4326", always_xy=True)
            native = _pixel_ground_m(dataset.transform, to_lonlat, dataset.width / 2,
                                     dataset.height / 2)
            self._open[epoch] = (dataset, to_crs, to_lonlat, native)
        return self._open[epoch]

    def native_gsd_m(self, epoch: str) -> float:
        """Ground metres per pixel of the raster of ``epoch``."""
        return self._dataset(epoch)[3]

    def window(self, epoch: str, lon: float, lat: float, half_m: float,
               gsd_m: float) -> MapWindow:
        """The window of ``half_m`` ground metres either side of (lon, lat), at ``gsd_m`` metres
        per pixel or the raster's own where that is coarser; outside the raster is not valid."""
        key = (epoch, round(lon, 7), round(lat, 7), round(half_m, 1), round(gsd_m, 3))
        if key not in self._windows:
            self._windows[key] = self._read(epoch, lon, lat, half_m, gsd_m)
            if len(self._windows) > self.size:
                self._windows.popitem(last=False)
        self._windows.move_to_end(key)
        return self._windows[key]

    def _read(self, epoch, lon, lat, half_m, gsd_m) -> MapWindow:
        from rasterio.enums import Resampling
        from rasterio.transform import Affine
        from rasterio.windows import from_bounds

        dataset, to_crs, to_lonlat, native = self._dataset(epoch)
        entry = self.inputs[epoch]
        gsd = max(float(gsd_m), native)
        corner_lon, corner_lat = from_local(lon, lat, [-half_m, half_m, half_m, -half_m],
                                            [half_m, half_m, -half_m, -half_m])
        xs, ys = to_crs.transform(corner_lon, corner_lat)
        window = from_bounds(min(xs), min(ys), max(xs), max(ys), dataset.transform)
        side = max(8, math.ceil(2 * half_m / gsd))
        # A window inside the raster at the raster's own resolution is read directly: the same
        # pixels as a boundless read, which goes through a virtual raster, in less than half
        # the time. A window over the raster's edge, or coarser than the raster, is read
        # boundless: coarser, a direct read of a JPEG raster decodes its blocks whole into
        # GDAL's cache (the 20,480 px benchmark raster: 457 MiB peak against 251).
        direct = (window.col_off >= 0 and window.row_off >= 0
                  and window.col_off + window.width <= dataset.width
                  and window.row_off + window.height <= dataset.height
                  and max(window.width, window.height) <= side + 1)
        samples = dataset.read(list(entry.bands), window=window, out_shape=(len(entry.bands),
                               side, side), resampling=Resampling.average,
                               boundless=not direct, masked=True)
        mask = np.ma.getmaskarray(samples).any(axis=0)
        filled = np.ma.filled(samples, 0)
        pixels = np.ascontiguousarray(np.moveaxis(entry.scaling.apply(filled), 0, -1))
        if pixels.shape[2] == 1:
            pixels = np.repeat(pixels, 3, axis=2)
        transform = dataset.window_transform(window) @ Affine.scale(window.width / side,
                                                                    window.height / side)
        ground = _pixel_ground_m(transform, to_lonlat, side / 2, side / 2)
        centre_x, centre_y = to_crs.transform(lon, lat)
        north_lon, north_lat = from_local(lon, lat, 0.0, 100.0)
        north_x, north_y = to_crs.transform(north_lon, north_lat)
        column, row = ~transform @ (north_x, north_y)
        column0, row0 = ~transform @ (centre_x, centre_y)
        north = math.degrees(math.atan2(column - column0, row0 - row))
        return MapWindow(pixels[..., :3], ~mask, transform, to_lonlat, ground, north)


def _pixel_ground_m(transform, to_lonlat, column: float, row: float) -> float:
    """Ground metres of one pixel of ``transform`` at (column, row) (the larger side)."""
    from geotiles.geodesy import haversine_m

    points = [transform @ (column + dx, row + dy) for dx, dy in ((0, 0), (1, 0), (0, 1))]
    lons, lats = to_lonlat.transform(*np.array(points).T)
    return float(max(haversine_m(lons[0], lats[0], lons[1], lats[1]),
                     haversine_m(lons[0], lats[0], lons[2], lats[2])))
