"""Running a cut: each work unit cut on one core (:func:`cut_chunk`), in this process or in a pool
of ``workers`` processes, into a staged folder that replaces the output when the index is in."""

from __future__ import annotations

import importlib
import os
import sys
import threading
import time
from collections.abc import Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import ExitStack
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import cv2
import numpy as np
import rasterio
from tqdm import tqdm

from ..buffers import release
from ..errors import InputError, describe_failure
from ..outputs import check_destination, staged_folder
from ..timing import StageTimes
from .encode import _write_file, encode_tile
from .index_rows import TileRow, tile_path, write_cut_index, write_world_files
from .plan import CutOptions, Plan, WorkUnit, check_plan, plan_cut, work_units
from .read import (
    _scale_buffers,
    _scale_windows,
    keep_datasets_open_in_worker,
    keeping_datasets_open,
    keeps_datasets_open,
    open_dataset,
)
from .warp import TileRenderer

# GDAL's block cache per process: it keeps the blocks that the windows of neighbouring chunks
# share, and serves the scales of one chunk from one decode in a file with overviews.
GDAL_CACHE_BYTES = 256 * 1024 * 1024  # rasterio passes a bare number to GDAL as bytes
INDEX_MODULE = "geotiles.index"


@dataclass(frozen=True)
class _Chunk:
    """The tiles at positions [start, stop) of one chunk being cut into ``staging``."""

    plan: Plan
    flat: np.ndarray
    ids: list[str]
    staging: Path
    start: int
    stop: int
    times: StageTimes

    def cut_tiles(self, renderer: TileRenderer, source_index: int, scale: int) -> list[TileRow]:
        """Render, check, encode and write the tiles of one scale of one input."""
        options, ids = self.plan.options, self.ids
        epoch = self.plan.sources[source_index].source.epoch
        (self.staging / tile_path(epoch, scale, ids[0], options.image_format)).parent.mkdir(
            parents=True, exist_ok=True)
        root = str(self.staging)
        clock = time.perf_counter
        # Per-tile stages are summed by hand: three context managers per tile cost about
        # 1 % of the cut (cProfile of one chunk).
        resample = encode = write = 0.0
        kept = []
        for k in range(self.start, self.stop):
            began = clock()
            tile = renderer.render(k)
            invalid = 1.0 - cv2.mean(tile)[tile.shape[2] - 1] / 255.0 if renderer.checked[k] else 0.0
            if invalid > options.max_invalid + 1e-6:
                resample += clock() - began
                continue
            if invalid > 1e-6:  # invalid pixels are black
                tile = np.where(tile[..., -1:] >= 128, tile, 0).astype(np.uint8)
            rendered_at = clock()
            encoded = encode_tile(tile, options.image_format, options.quality)
            encoded_at = clock()
            _write_file(os.path.join(root, tile_path(epoch, scale, ids[k], options.image_format)), encoded)
            written_at = clock()
            resample += rendered_at - began
            encode += encoded_at - rendered_at
            write += written_at - encoded_at
            kept.append(TileRow(int(self.flat[k]), source_index, scale, round(invalid, 6)))
        self.times.add({"resample": resample, "encode": encode, "write": write})
        return kept


def cut_chunk(plan: Plan, flat: np.ndarray, staging: Path, start: int = 0,
              stop: int | None = None) -> tuple[list[TileRow], dict[str, float]]:
    """Cut the tiles at positions [start, stop) of one chunk (``flat``, its locations): all of
    them by default, or a band of whole rows (a WorkUnit).

    Returns the rows of the tiles kept and the seconds spent per stage (read, decimate,
    resample, encode, write).
    """
    options, grid = plan.options, plan.grid
    stop = len(flat) if stop is None else stop
    if start >= stop:
        return [], {}
    band = (start, stop) != (0, len(flat))
    xs, ys = grid.xy(flat)
    chunk = _Chunk(plan, flat, grid.location_ids(flat), staging, start, stop, StageTimes())
    kept = []
    with ExitStack() as closers:
        if not keeps_datasets_open():
            closers.callback(release)  # a lone chunk keeps no working arrays after it
        for source_index, source_plan in enumerate(plan.sources):
            source = source_plan.source
            dataset = open_dataset(source, closers)
            windows = _scale_windows(dataset, grid, source_plan, options, xs, ys)
            if not any(windows):
                continue
            needed = (_scale_windows(dataset, grid, source_plan, options, xs[start:stop], ys[start:stop])
                      if band else None)
            for scale, buffer, transform, rows in _scale_buffers(dataset, source, windows, chunk.times, needed):
                with chunk.times.stage("resample"):
                    renderer = TileRenderer(grid.crs, dataset.crs, buffer, transform, rows, xs, ys,
                                            options.footprint_m(scale), options.tile_px)
                kept += chunk.cut_tiles(renderer, source_index, scale)
    return kept, dict(chunk.times.seconds)


def _run_unit(plan: Plan, unit: WorkUnit, staging: Path) -> tuple[int, list[TileRow], dict[str, float]]:
    """Cut one work unit on one core: returns (locations done, tiles kept, seconds per stage)."""
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)  # one worker, one core: --workers is the parallelism
    failure = None
    try:
        with rasterio.Env(GDAL_CACHEMAX=GDAL_CACHE_BYTES):  # worker processes start with GDAL's default
            kept, seconds = cut_chunk(plan, unit.flat, staging, unit.start, unit.stop)
    except Exception as exc:
        # GDAL's message, which names the file, lives in the exception chain, which pickling
        # to the parent process drops: word it here.
        message = describe_failure(exc)
        if message is None:
            raise
        failure = InputError(None, message)
    finally:
        cv2.setNumThreads(threads)
    if failure is not None:
        # Raised outside the handler, so without a chain: Dask pickles an exception's chain,
        # and rasterio's errors do not unpickle (the client would get a bare Exception).
        raise failure
    return unit.stop - unit.start, kept, seconds


def cut(rasters: Iterable[str | os.PathLike], out: str | os.PathLike, options: CutOptions = CutOptions(),
        *, workers: int = 1, overwrite: bool = False, force: bool = False, progress: bool = False,
        times: StageTimes | None = None) -> Path:
    """Cut ``rasters`` (epochs of one area) into tiles under ``out`` with ``out/index.gpkg``.

    :func:`geotiles.cut.dask.cut_on_dask` runs the same work units on a Dask cluster instead of
    ``workers`` local processes.

    ``force`` lets a plan past :data:`MAX_PLANNED_TILES` or the estimated free disk go ahead.
    ``times``, when given, collects the seconds spent per stage, summed over worker processes.
    """
    out = Path(out)
    with rasterio.Env(GDAL_CACHEMAX=GDAL_CACHE_BYTES):
        return _cut(list(rasters), out, options, workers, overwrite, force, progress,
                    times or StageTimes())


def _cut(rasters, out: Path, options: CutOptions, workers: int, overwrite: bool, force: bool,
         progress: bool, times: StageTimes) -> Path:
    check_destination(out, rasters, overwrite=overwrite, command="geotiles cut")  # before planning
    with times.stage("plan"):
        plan = plan_cut(rasters, options)
    check_plan(plan, out, force=force)
    with staged_folder(out, "geotiles cut", rasters, overwrite=overwrite) as staging:
        kept = _execute(plan, staging, workers, progress, times)
        finish_cut(plan, kept, staging, out, times)
    from ..index import INDEX_FILE  # imported late, as in write_cut_index

    return Path(os.path.abspath(out)) / INDEX_FILE


def finish_cut(plan: Plan, kept: list[TileRow], staging: Path, out: Path, times: StageTimes) -> None:
    """The index (and world files) of the sorted ``kept`` rows of a cut into ``staging``."""
    if not kept:
        raise InputError(
            plan.sources[0].source.path if len(plan.sources) == 1 else out,
            f"no tile has at most {plan.options.max_invalid:g} of nodata; nothing to index",
        )
    with times.stage("index"):
        write_cut_index(plan, kept, staging)
        if plan.options.world_files:
            write_world_files(plan, kept, staging)


def import_index_meanwhile() -> None:
    """Import the index writer (geopandas and pandas, about 0.9 s) in a thread, for a process
    that waits while others cut: the index stage then does not wait for the import."""
    if INDEX_MODULE not in sys.modules:
        threading.Thread(target=importlib.import_module, args=(INDEX_MODULE,), daemon=True).start()


def _execute(plan: Plan, staging: Path, workers: int, progress: bool, times: StageTimes) -> list[TileRow]:
    units = work_units(plan, workers)
    kept: list[TileRow] = []
    bar = tqdm(total=plan.grid.size, unit="loc", desc="cut", disable=not progress)
    with bar:
        if workers == 1:
            with keeping_datasets_open():
                for unit in units:
                    done, rows, seconds = _run_unit(plan, unit, staging)
                    kept.extend(rows)
                    times.add(seconds)
                    bar.update(done)
        else:
            context = get_context("spawn")
            with ProcessPoolExecutor(workers, mp_context=context, initializer=keep_datasets_open_in_worker) as pool:
                # One unit at a time, in order: a worker takes the next when it is done.
                futures = [pool.submit(_run_unit, plan, unit, staging) for unit in units]
                import_index_meanwhile()
                for future in as_completed(futures):
                    done, rows, seconds = future.result()
                    kept.extend(rows)
                    times.add(seconds)
                    bar.update(done)
    kept.sort()
    return kept
