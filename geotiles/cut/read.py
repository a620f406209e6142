"""Reading a chunk's windows of the inputs: decoded once, decimated per scale to about the tile
resolution, into interleaved uint8 buffers (colour bands and a 0/255 validity band).

A file with overviews is read decimated by GDAL; any other file is decoded once at full
resolution over the union of the scales' windows and box-averaged in memory by OpenCV. The
datasets of a cut stay open from one chunk to the next (:func:`keeping_datasets_open`), so
GDAL's block cache keeps the blocks that neighbouring chunks share.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Hashable, Iterator
from contextlib import ExitStack, contextmanager

import cv2
import numpy as np
from rasterio.enums import Resampling
from rasterio.io import DatasetReader
from rasterio.transform import Affine
from rasterio.warp import transform_bounds
from rasterio.windows import Window, from_bounds

from ..buffers import release, reused
from ..raster import RasterSource, all_valid
from ..timing import StageTimes
from .plan import CutOptions, SourcePlan


def _pixel_window(window: Window, full: Window) -> Window | None:
    """The window grown to whole pixels and clipped to the raster, or None outside it."""
    col0 = max(0, math.floor(window.col_off))
    row0 = max(0, math.floor(window.row_off))
    col1 = min(full.width, math.ceil(window.col_off + window.width))
    row1 = min(full.height, math.ceil(window.row_off + window.height))
    if col1 <= col0 or row1 <= row0:
        return None
    return Window(col0, row0, col1 - col0, row1 - row0)


def _whole_blocks(start: int, stop: int, factor: int, limit: int) -> tuple[int, int]:
    """[start, stop) grown evenly on both sides, within [0, limit), to a multiple of ``factor``
    where the raster allows: OpenCV's box average is then exact and several times faster."""
    length = -(-(stop - start) // factor) * factor
    if length > limit:
        return start, stop
    start = min(max(0, start - (length - (stop - start)) // 2), limit - length)
    return start, start + length


def _scale_windows(dataset, grid, source_plan: SourcePlan, options: CutOptions, xs, ys):
    """Per scale, (pixel window covering the chunk's tiles, decimation factor) or None outside."""
    full = Window(0, 0, dataset.width, dataset.height)
    windows = []
    for scale in range(options.scales):
        footprint = options.footprint_m(scale)
        half = footprint / 2 + 2 * source_plan.ground_res_m
        bounds = transform_bounds(
            grid.crs, dataset.crs, xs.min() - half, ys.min() - half,
            xs.max() + half, ys.max() + half, densify_pts=21,
        )
        window = _pixel_window(from_bounds(*bounds, transform=dataset.transform), full)
        factor = max(1, int(footprint / options.tile_px / source_plan.ground_res_m))
        windows.append(None if window is None else (window, factor))
    return windows


def _interleaved(bands, valid: np.ndarray | None, source: RasterSource, key=None) -> np.ndarray:
    """Rows x cols x (colour bands + a 0/255 validity band), uint8, from raw sample planes; with
    a ``key``, in memory kept under it (geotiles.buffers).

    OpenCV interleaves ten times faster than numpy's dstack."""
    shape = bands[0].shape
    if valid is None:
        mask = np.full(shape, 255, np.uint8) if key is None else reused((key, "mask"), shape, np.uint8)
        mask.fill(255)
    else:
        mask = np.where(valid > 0, 255, 0).astype(np.uint8)
    out = None if key is None else reused((key, "interleaved"), (*shape, len(bands) + 1), np.uint8)
    return cv2.merge([*(source.scaling.apply(band) for band in bands), mask], dst=out)


def _read_decimated(dataset, source: RasterSource, window: Window, factor: int):
    """The window decimated by ``factor`` by GDAL (average; the mask nearest), from the file's
    overviews where it has them, as an interleaved buffer with its transform."""
    shape = (max(1, math.ceil(window.height / factor)), max(1, math.ceil(window.width / factor)))
    data = dataset.read(
        list(source.bands), window=window, out_shape=(len(source.bands), *shape),
        resampling=Resampling.average if factor > 1 else Resampling.nearest,
    )
    valid = dataset.dataset_mask(window=window, out_shape=shape, resampling=Resampling.nearest)
    transform = dataset.window_transform(window) @ Affine.scale(
        window.width / shape[1], window.height / shape[0]
    )
    return _interleaved(data, valid, source), transform


def _decimate(samples, valid, outer: Window, window: Window, factor: int, source: RasterSource, dataset,
              key=None):
    """The part ``window`` of a full-resolution read over ``outer``, box-averaged by ``factor``
    as GDAL's average resampling does (validity: nearest, as GDAL's mask decimation), as an
    interleaved buffer with its transform; with a ``key``, in memory kept under it."""
    rows = slice(window.row_off - outer.row_off, window.row_off - outer.row_off + window.height)
    cols = slice(window.col_off - outer.col_off, window.col_off - outer.col_off + window.width)
    height, width = -(-window.height // factor), -(-window.width // factor)
    bands = [
        band[rows, cols] if factor == 1 else cv2.resize(
            band[rows, cols], (width, height), interpolation=cv2.INTER_AREA,
            dst=None if key is None else reused((key, "band", i), (height, width), band.dtype))
        for i, band in enumerate(samples)
    ]
    if valid is not None:  # the source pixel under each output pixel's centre
        pick_rows = rows.start + ((np.arange(height) + 0.5) * window.height / height).astype(int)
        pick_cols = cols.start + ((np.arange(width) + 0.5) * window.width / width).astype(int)
        valid = valid[np.ix_(pick_rows, pick_cols)]
    return _interleaved(bands, valid, source, key), _decimated_transform(dataset, window, height, width)


def _decimated_transform(dataset, window: Window, height: int, width: int) -> Affine:
    """The transform of ``window`` decimated to ``height`` x ``width`` pixels."""
    return dataset.window_transform(window) @ Affine.scale(window.width / width, window.height / height)


def _band_rows(window: Window, factor: int, needed: Window) -> tuple[int, int]:
    """The rows [first, stop) of the decimated buffer of ``window`` that cover ``needed`` (the
    window of a band's tiles), in whole decimation blocks of ``window``'s own lattice, so that
    they hold the same values as the whole window decimated. A window that is not whole blocks
    (no room to grow it) is decimated whole."""
    height = -(-window.height // factor)
    if window.height % factor or window.width % factor:
        return 0, height
    first = max(0, (needed.row_off - window.row_off) // factor)
    stop = min(height, -(-(needed.row_off + needed.height - window.row_off) // factor))
    return first, max(first, stop)


def _grown_windows(dataset, windows, needed) -> dict:
    """Per scale with a window: (the window grown to whole decimation blocks, the part of it to
    decode, the factor, the rows of the decimated buffer that part fills)."""
    grown = {}
    for scale, planned in enumerate(windows):
        if planned is not None:
            window, factor = planned
            col0, col1 = _whole_blocks(window.col_off, window.col_off + window.width, factor, dataset.width)
            row0, row1 = _whole_blocks(window.row_off, window.row_off + window.height, factor, dataset.height)
            whole = Window(col0, row0, col1 - col0, row1 - row0)
            rows = (0, -(-whole.height // factor))
            if needed is not None:
                band = needed[scale][0] if needed[scale] is not None else None
                rows = _band_rows(whole, factor, band) if band is not None else (0, 0)
            part = whole
            if rows != (0, -(-whole.height // factor)):
                part = Window(col0, row0 + rows[0] * factor, whole.width, (rows[1] - rows[0]) * factor)
            grown[scale] = (whole, part, factor, rows)
    return grown


def _scale_buffers(dataset, source: RasterSource, windows, times: StageTimes, needed=None):
    """(scale, interleaved buffer, its transform, its filled rows) for each scale with a window.

    A file with overviews is read decimated by GDAL, once per scale, from the overview it picks
    (less to decode than full resolution). Any other file is decoded once over the union of the
    scales' windows, each grown to whole decimation blocks, and decimated in memory per scale:
    GDAL would decode the window again per scale once it outgrows its block cache, and its
    averaging costs more than the decoding.

    ``needed``, per scale, the windows that a band of the chunk's tiles needs: then only the rows
    of whole decimation blocks that cover them are decoded and decimated (the rest of the buffer
    is zero), in the same lattice, so the band's tiles come out as the whole chunk's do.
    """
    if dataset.overviews(source.bands[0]):  # GDAL's decimation depends on the window: read it whole
        for scale, planned in enumerate(windows):
            if planned is not None:
                with times.stage("read"):
                    buffer, transform = _read_decimated(dataset, source, *planned)
                yield scale, buffer, transform, (0, buffer.shape[0])
        return
    grown = _grown_windows(dataset, windows, needed)
    parts = [part for _, part, _, _ in grown.values() if part.height > 0]
    if parts:
        col0 = min(w.col_off for w in parts)
        row0 = min(w.row_off for w in parts)
        outer = Window(col0, row0, max(w.col_off + w.width for w in parts) - col0,
                       max(w.row_off + w.height for w in parts) - row0)
        with times.stage("read"):
            # into kept memory: fresh arrays of this size cost their page faults every chunk
            samples = dataset.read(list(source.bands), window=outer, out=reused(
                "samples", (len(source.bands), outer.height, outer.width), dataset.dtypes[source.bands[0] - 1]))
            valid = None if all_valid(dataset) else dataset.dataset_mask(window=outer)
    for scale, (whole, part, factor, rows) in grown.items():
        with times.stage("decimate"):
            if part is whole:
                buffer, transform = _decimate(samples, valid, outer, whole, factor, source, dataset, key=scale)
            else:  # a band: its rows of the whole window's buffer, the rest zero (invalid)
                shape = (-(-whole.height // factor), -(-whole.width // factor), len(source.bands) + 1)
                buffer = reused((scale, "band buffer"), shape, np.uint8)
                buffer.fill(0)
                if part.height > 0:
                    buffer[rows[0]:rows[1]] = _decimate(samples, valid, outer, part, factor, source, dataset,
                                                        key=scale)[0]
                transform = _decimated_transform(dataset, whole, shape[0], shape[1])
        yield scale, buffer, transform, rows


# While a cut runs, its datasets stay open from one chunk to the next (in a worker process, until
# it exits): GDAL drops a dataset's cached blocks when it is closed, and a chunk shares the blocks
# under its overlap with the chunk before. Per thread, as GDAL handles are.
_kept_open = threading.local()


@contextmanager
def keeping_datasets_open() -> Iterator[None]:
    """Within the block, this thread's datasets of a cut stay open from one chunk to the next;
    at its end they close and the thread's working arrays are released."""
    with ExitStack() as closers:
        _kept_open.datasets = (closers, {})
        try:
            yield
        finally:
            del _kept_open.datasets
            release()


def keep_datasets_open_in_worker() -> None:
    """In a worker process of a cut: keep the datasets open until the process exits."""
    _kept_open.datasets = (ExitStack(), {})


def keep_datasets_open_for(key: Hashable) -> None:
    """In a long-lived worker thread (a Dask worker's), keep datasets open from one task of a
    cut (``key``) to the next; a task of another cut closes them first, so a file replaced since
    is opened afresh. The thread's working arrays (geotiles.buffers, a few hundred MB, as much
    as the GDAL block cache) are kept alike, until a task of another cut or the worker's end."""
    if getattr(_kept_open, "key", None) != key:
        kept = getattr(_kept_open, "datasets", None)
        if kept is not None:
            kept[0].close()
        release()  # and its working arrays: another cut may want other sizes
        keep_datasets_open_in_worker()
        _kept_open.key = key


def keeps_datasets_open() -> bool:
    """Whether this thread keeps its datasets (and working arrays) from one chunk to the next."""
    return getattr(_kept_open, "datasets", None) is not None


def open_dataset(source: RasterSource, closers: ExitStack) -> DatasetReader:
    """The source opened, until ``closers`` closes, or longer within keeping_datasets_open."""
    kept = getattr(_kept_open, "datasets", None)
    if kept is None:
        return closers.enter_context(source.open())
    kept_closers, datasets = kept
    if source not in datasets:
        datasets[source] = kept_closers.enter_context(source.open())
    return datasets[source]
