"""Rendering north-up tiles from a decimated buffer: per tile an affine map from tile pixels to
buffer pixels, fitted on exact CRS transforms and resampled bilinearly by OpenCV, or GDAL's
exact warper for a tile whose map is not affine to within :data:`AFFINE_TOLERANCE_PX`."""

from __future__ import annotations

import cv2
import numpy as np
from pyproj import CRS, Transformer
from rasterio.crs import CRS as RasterioCRS
from rasterio.enums import Resampling
from rasterio.transform import Affine, from_origin
from rasterio.warp import reproject

from ..buffers import reused

# Largest deviation (in buffer pixels) of the true map from its affine fit that is rendered by
# the affine resampler; beyond it a tile goes through GDAL's exact warper.
AFFINE_TOLERANCE_PX = 0.05


def tile_affines(ground_crs: CRS, src_crs: RasterioCRS, buffer_transform: Affine, xs: np.ndarray, ys: np.ndarray,
                 footprint: float, tile_px: int) -> tuple[np.ndarray, np.ndarray]:
    """Per tile, the affine map from tile pixel coordinates to buffer pixel coordinates.

    The exact map (ground CRS -> raster CRS -> buffer pixels) is evaluated with pyproj on a 3 x 3
    lattice over each tile and fitted by least squares; over one tile it is affine to far below
    a pixel for any CRS in practice, and the returned residual (buffer pixels) lets the caller
    check that. Coefficients are in PIL's AFFINE order; both sides use continuous coordinates
    whose pixel centres lie at +0.5.
    """
    lattice = np.array([0.0, tile_px / 2, tile_px])
    u, v = [a.ravel() for a in np.meshgrid(lattice, lattice)]
    gsd = footprint / tile_px
    gx = (xs[:, None] - footprint / 2) + u[None, :] * gsd
    gy = (ys[:, None] + footprint / 2) - v[None, :] * gsd
    sx, sy = Transformer.from_crs(ground_crs, src_crs, always_xy=True).transform(gx, gy)
    col, row = ~buffer_transform @ (sx, sy)
    design = np.stack([u, v, np.ones_like(u)], axis=1)  # (9, 3)
    solve, *_ = np.linalg.lstsq(design, np.concatenate([col, row]).T, rcond=None)
    coeffs = np.concatenate([solve[:, : len(xs)].T, solve[:, len(xs):].T], axis=1)  # (N, 6)
    fitted_col = design @ solve[:, : len(xs)]
    fitted_row = design @ solve[:, len(xs):]
    residual = np.maximum(np.abs(fitted_col - col.T).max(axis=0), np.abs(fitted_row - row.T).max(axis=0))
    return coeffs, residual


def warp_tile(stack: np.ndarray, src_transform: Affine, src_crs: RasterioCRS, ground_crs: CRS, x: float, y: float,
              footprint: float, tile_px: int) -> np.ndarray:
    """One north-up ground square centred on (x, y) warped by GDAL: exact for any CRS, slower.

    ``stack`` is bands-first, and so is the result."""
    out = np.zeros((stack.shape[0], tile_px, tile_px), dtype=stack.dtype)
    gsd = footprint / tile_px
    reproject(
        source=stack, destination=out, src_transform=src_transform, src_crs=src_crs,
        dst_transform=from_origin(x - footprint / 2, y + footprint / 2, gsd, gsd),
        dst_crs=ground_crs, resampling=Resampling.bilinear, src_nodata=None, dst_nodata=None,
    )
    return out


def opencv_matrices(coeffs: np.ndarray) -> np.ndarray:
    """Per tile, the 2 x 3 matrix that OpenCV's inverse-map warp takes for PIL-order ``coeffs``.

    OpenCV samples with pixel centres at whole coordinates, the fit with centres at +0.5 on both
    sides, hence the half-pixel terms."""
    a, b, c, d, e, f = coeffs.T
    return np.stack([np.stack([a, b, c + (a + b) / 2 - 0.5], axis=1),
                     np.stack([d, e, f + (d + e) / 2 - 0.5], axis=1)], axis=1)


def render_tile(buffer: np.ndarray, matrix: np.ndarray, tile_px: int, out: np.ndarray | None = None) -> np.ndarray:
    """Bilinear affine resampling of an interleaved uint8 buffer (outside it: 0, so invalid),
    by one of :func:`opencv_matrices`, into ``out`` if given.

    OpenCV's fixed-point bilinear places samples to 1/32 pixel and rounds once to uint8.
    """
    return cv2.warpAffine(
        buffer, matrix, (tile_px, tile_px), dst=out, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_CONSTANT, borderValue=0,
    ).reshape(tile_px, tile_px, buffer.shape[2])


def _surely_valid(buffer: np.ndarray, coeffs: np.ndarray, tile_px: int) -> np.ndarray:
    """Per tile, whether its affine rendering is valid everywhere without looking: the buffer is
    valid everywhere and every sample lies a pixel inside it, so that each bilinear validity is
    exactly 255 (OpenCV's weights sum to one exactly). Saves averaging most tiles' validity."""
    height, width = buffer.shape[:2]
    if cv2.minMaxLoc(cv2.extractChannel(buffer, buffer.shape[2] - 1))[0] < 255:
        return np.zeros(len(coeffs), bool)
    centres = np.array([0.5, tile_px - 0.5])  # the outermost tile pixel centres
    u, v = (grid.ravel() for grid in np.meshgrid(centres, centres))
    a, b, c, d, e, f = (column[:, None] for column in coeffs.T)
    col = a * u + b * v + c - 0.5  # buffer coordinates with pixel centres at whole numbers
    row = d * u + e * v + f - 0.5
    return ((col.min(axis=1) >= 1) & (col.max(axis=1) <= width - 2)
            & (row.min(axis=1) >= 1) & (row.max(axis=1) <= height - 2))


class TileRenderer:
    """The tiles of one chunk at one scale, from its buffer: the maps are fitted over the whole
    chunk against the whole chunk's buffer, whatever part of it is cut, so that the same numbers
    give the same bytes."""

    def __init__(self, ground_crs: CRS, src_crs: RasterioCRS, buffer: np.ndarray, transform: Affine,
                 rows: tuple[int, int], xs: np.ndarray, ys: np.ndarray, footprint: float,
                 tile_px: int):
        self.ground_crs, self.src_crs = ground_crs, src_crs
        self.buffer, self.transform = buffer, transform
        self.xs, self.ys, self.footprint, self.tile_px = xs, ys, footprint, tile_px
        coeffs, residual = tile_affines(ground_crs, src_crs, transform, xs, ys, footprint, tile_px)
        self.matrices = opencv_matrices(coeffs)
        self.affine = residual <= AFFINE_TOLERANCE_PX
        filled = coeffs.copy()
        filled[:, 5] -= rows[0]  # the same maps into the filled rows only
        # Whether a tile's validity must be measured: not where it is surely all valid.
        self.checked = ~(_surely_valid(buffer[rows[0]:rows[1]], filled, tile_px) & self.affine)
        self._rendered = reused("tile", (tile_px, tile_px, buffer.shape[2]), np.uint8)
        self._planar = None  # bands-first copy for GDAL's warper, made if a tile needs it

    def render(self, k: int) -> np.ndarray:
        """Tile ``k`` of the chunk, rows x cols x (colour bands, validity)."""
        if self.affine[k]:
            return render_tile(self.buffer, self.matrices[k], self.tile_px, self._rendered)
        if self._planar is None:
            self._planar = np.ascontiguousarray(np.moveaxis(self.buffer, -1, 0))
        return np.moveaxis(warp_tile(self._planar, self.transform, self.src_crs, self.ground_crs,
                                     self.xs[k], self.ys[k], self.footprint, self.tile_px), 0, -1)
