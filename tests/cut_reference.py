"""The tile renderer `geotiles cut` used before it decoded each chunk once (kept as a reference).

Per chunk and scale: a GDAL decimated read (average) of the window, then per tile PIL's float
bilinear affine resampling of every band, or GDAL's warper where the map is not affine enough.
Slow (float per band) but straightforward; tests compare the fast renderer against it.
"""

from __future__ import annotations

import math

import numpy as np
from PIL import Image
from rasterio.enums import Resampling
from rasterio.transform import Affine
from rasterio.warp import transform_bounds
from rasterio.windows import Window, from_bounds

from geotiles.cut.read import _pixel_window
from geotiles.cut.warp import AFFINE_TOLERANCE_PX, tile_affines, warp_tile


def _read_buffer(dataset, source, window, factor):
    shape = (max(1, math.ceil(window.height / factor)), max(1, math.ceil(window.width / factor)))
    data = dataset.read(
        list(source.bands), window=window, out_shape=(len(source.bands), *shape),
        resampling=Resampling.average if factor > 1 else Resampling.nearest,
    )
    valid = dataset.dataset_mask(window=window, out_shape=shape, resampling=Resampling.nearest)
    stack = np.concatenate([source.scaling.apply(data), np.where(valid > 0, 255, 0).astype(np.uint8)[None]])
    transform = dataset.window_transform(window) @ Affine.scale(window.width / shape[1], window.height / shape[0])
    return stack, transform


def reference_tiles(plan, flat):
    """{(location, source index, scale): (rows x cols x bands uint8, nodata fraction)} of the
    tiles the old renderer kept, blanked where invalid as the cutter does."""
    options, grid = plan.options, plan.grid
    xs, ys = grid.xy(flat)
    n = options.tile_px
    tiles = {}
    for source_index, source_plan in enumerate(plan.sources):
        source = source_plan.source
        with source.open() as dataset:
            full = Window(0, 0, dataset.width, dataset.height)
            for scale in range(options.scales):
                footprint = options.footprint_m(scale)
                half = footprint / 2 + 2 * source_plan.ground_res_m
                bounds = transform_bounds(grid.crs, dataset.crs, xs.min() - half, ys.min() - half,
                                          xs.max() + half, ys.max() + half, densify_pts=21)
                window = _pixel_window(from_bounds(*bounds, transform=dataset.transform), full)
                if window is None:
                    continue
                factor = max(1, int(footprint / n / source_plan.ground_res_m))
                stack, transform = _read_buffer(dataset, source, window, factor)
                bands = [Image.fromarray(band.astype(np.float32)) for band in stack]
                coeffs, residual = tile_affines(grid.crs, dataset.crs, transform, xs, ys, footprint, n)
                for k in range(len(flat)):
                    if residual[k] <= AFFINE_TOLERANCE_PX:
                        tile = np.stack([
                            np.asarray(band.transform((n, n), Image.AFFINE, tuple(coeffs[k]), Image.BILINEAR))
                            for band in bands
                        ])
                        tile = np.clip(np.rint(tile), 0, 255).astype(np.uint8)
                    else:
                        tile = warp_tile(stack, transform, dataset.crs, grid.crs, xs[k], ys[k], footprint, n)
                    mask, pixels = tile[-1], tile[:-1]
                    invalid = 1.0 - float(mask.mean()) / 255.0
                    if invalid > options.max_invalid + 1e-6:
                        continue
                    if invalid > 1e-6:
                        pixels = np.where(mask >= 128, pixels, 0).astype(np.uint8)
                    tiles[(int(flat[k]), source_index, scale)] = (np.moveaxis(pixels, 0, -1), invalid)
    return tiles
