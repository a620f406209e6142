"""A lon/lat cell index: the rows within a radius of a point without a scan of every row.

Rows are ordered by the cell of a regular lon/lat grid (``cell_deg`` degrees a side) they lie in,
cell keys row-major, so the cells of one grid row that a query's bounding box spans are one
contiguous run of the order: a query costs two binary searches per grid row of its box, then an
exact haversine test of the rows in those runs only. The box is a superset of the spherical cap
(exact latitude bounds, the cap's widest longitude extent), widened for rounding, so the answer
is exactly the rows a full haversine scan would keep, in ascending order.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from geotiles.geodesy import EARTH_RADIUS_M, haversine_m

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

# About 1.1 km of latitude: a prior radius of a few hundred metres to a few km spans a handful of
# cells, and a 10M-tile gallery has a few hundred thousand cells at most.
CELL_DEG = 0.01
# Relative widening of the box, far above the rounding of the trigonometry that sizes it.
MARGIN = 1e-9


class LonLatCells:
    def __init__(self, lon: ArrayLike, lat: ArrayLike, cell_deg: float = CELL_DEG):
        self.lon = np.asarray(lon, dtype=np.float64)
        self.lat = np.asarray(lat, dtype=np.float64)
        self.cell_deg = cell_deg
        self.columns = int(np.ceil(360 / cell_deg))
        self.rows = int(np.ceil(180 / cell_deg))
        keys = self._row(self.lat) * self.columns + self._column(self.lon)
        self.order = np.argsort(keys, kind="stable")
        self.sorted_keys = keys[self.order]

    def _row(self, lat):
        row = np.floor((np.asarray(lat) + 90) / self.cell_deg)
        return np.clip(row, 0, self.rows - 1).astype(np.int64)

    def _column(self, lon):
        wrapped = np.mod(np.asarray(lon, dtype=np.float64) + 180, 360)
        return np.clip(np.floor(wrapped / self.cell_deg), 0, self.columns - 1).astype(np.int64)

    def _column_ranges(self, lon: float, lat: float, angle: float) -> list[tuple[int, int]]:
        """Inclusive column ranges holding every longitude within ``angle`` (radians) of the
        point: the cap's widest extent, asin(sin angle / cos lat); every column when the cap
        holds a pole."""
        if abs(np.radians(lat)) + angle >= np.pi / 2:
            return [(0, self.columns - 1)]
        half_width = np.degrees(np.arcsin(min(1.0, np.sin(angle) / np.cos(np.radians(lat)))))
        half_width = half_width * (1 + MARGIN) + self.cell_deg * MARGIN
        if half_width >= 180:
            return [(0, self.columns - 1)]
        first = int(np.floor((lon - half_width + 180) / self.cell_deg))
        last = int(np.floor((lon + half_width + 180) / self.cell_deg))
        if last - first + 1 >= self.columns:
            return [(0, self.columns - 1)]
        first, last = first % self.columns, last % self.columns
        if first <= last:
            return [(first, last)]
        return [(first, self.columns - 1), (0, last)]  # across the antimeridian

    def candidates(self, lon: float, lat: float, radius_m: float) -> np.ndarray:
        """Rows in the cells of the query's bounding box (a superset of the answer)."""
        angle = radius_m / EARTH_RADIUS_M * (1 + MARGIN)
        reach = np.degrees(angle) + self.cell_deg * MARGIN
        first_row, last_row = self._row(lat - reach), self._row(lat + reach)
        runs = []
        for grid_row in range(int(first_row), int(last_row) + 1):
            for first, last in self._column_ranges(lon, lat, angle):
                start, stop = np.searchsorted(self.sorted_keys,
                                              [grid_row * self.columns + first,
                                               grid_row * self.columns + last + 1])
                if stop > start:
                    runs.append(self.order[start:stop])
        return np.concatenate(runs) if runs else np.empty(0, dtype=np.int64)

    def within(self, lon: float, lat: float, radius_m: float) -> np.ndarray:
        """Rows whose point lies within ``radius_m`` of (lon, lat), ascending: what
        ``np.flatnonzero(haversine_m(all) <= radius_m)`` gives."""
        rows = self.candidates(lon, lat, radius_m)
        distance = haversine_m(self.lon[rows], self.lat[rows], lon, lat)
        return np.sort(rows[distance <= radius_m])
