"""The location grid: regular in ground metres, whatever the CRS of the inputs.

Locations are laid out in a local transverse Mercator projection centred on the region (scale
factor 1 on its central meridian), which is conformal and whose scale error grows as
(distance / Earth radius)^2 / 2: 3e-7 at 5 km, 5e-5 at 60 km from the centre. Grid north there
differs from true north by the meridian convergence, under 0.02 degrees within 2 km at 47 N.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from pyproj import CRS, Transformer
from rasterio.crs import CRS as RasterioCRS
from rasterio.warp import transform_bounds


def ground_crs(lon0: float, lat0: float) -> CRS:
    """The grid's projection for a region centred on (lon0, lat0): conformal, so a grid that is
    square on the ground stays square (see the module notes for its scale error)."""
    return CRS.from_proj4(
        f"+proj=tmerc +lat_0={lat0:.9f} +lon_0={lon0:.9f} +k=1 +x_0=0 +y_0=0 +ellps=WGS84 +units=m +no_defs"
    )


@dataclass(frozen=True)
class LocationGrid:
    """Rows run north to south, columns west to east; ``origin`` is the centre of row 0, col 0."""

    crs_wkt: str
    origin_x: float
    origin_y: float
    spacing: float
    rows: int
    cols: int

    @cached_property
    def crs(self) -> CRS:
        return CRS.from_wkt(self.crs_wkt)

    @property
    def size(self) -> int:
        return self.rows * self.cols

    def xy(self, flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        row, col = np.divmod(np.asarray(flat), self.cols)
        return self.origin_x + col * self.spacing, self.origin_y - row * self.spacing

    def location_ids(self, flat: np.ndarray) -> list[str]:
        width = max(4, len(str(max(self.rows, self.cols) - 1)))
        row, col = np.divmod(np.asarray(flat), self.cols)
        return [f"r{r:0{width}d}c{c:0{width}d}" for r, c in zip(row, col)]

    def lonlat(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        to_wgs84 = Transformer.from_crs(self.crs, "EPSG:4326", always_xy=True)
        return to_wgs84.transform(x, y)


def region_crs(bounds_by_crs: list[tuple[object, tuple[float, float, float, float]]]) -> CRS:
    """The ground CRS centred on the union of bounds, each given in its own CRS."""
    lonlat = [transform_bounds(crs, "EPSG:4326", *b, densify_pts=21) for crs, b in bounds_by_crs]
    west = min(b[0] for b in lonlat)
    east = max(b[2] for b in lonlat)
    south = min(b[1] for b in lonlat)
    north = max(b[3] for b in lonlat)
    return ground_crs((west + east) / 2, (south + north) / 2)


def to_ground(crs: CRS | RasterioCRS, bounds: tuple[float, float, float, float],
              ground: CRS) -> tuple[float, float, float, float]:
    return transform_bounds(crs, ground, *bounds, densify_pts=21)


def grid_over(ground: CRS, ground_bounds: list[tuple[float, float, float, float]],
              spacing: float, smallest_tile_m: float) -> LocationGrid:
    """A grid over the union of ground bounds, each location's smallest tile inside it.

    The grid is centred in the union so that its margins are even.
    """
    left = min(b[0] for b in ground_bounds)
    bottom = min(b[1] for b in ground_bounds)
    right = max(b[2] for b in ground_bounds)
    top = max(b[3] for b in ground_bounds)
    width, height = right - left, top - bottom
    cols = int(math.floor((width - smallest_tile_m) / spacing + 1e-9)) + 1
    rows = int(math.floor((height - smallest_tile_m) / spacing + 1e-9)) + 1
    spare_x = width - smallest_tile_m - (cols - 1) * spacing
    spare_y = height - smallest_tile_m - (rows - 1) * spacing
    return LocationGrid(
        crs_wkt=ground.to_wkt(),
        origin_x=left + smallest_tile_m / 2 + spare_x / 2,
        origin_y=top - smallest_tile_m / 2 - spare_y / 2,
        spacing=spacing,
        rows=rows,
        cols=cols,
    )
