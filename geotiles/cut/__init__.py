"""Cutting rasters into multi-scale, north-up, ground-sized tiles around grid locations.

How it stays fast and bounded in memory: locations are processed in square chunks. For each
chunk and input, the window of the raster that covers all the chunk's tiles is decoded once at
full resolution and box-averaged per scale (OpenCV) to about the tile resolution; a file with
overviews is read decimated by GDAL instead (:mod:`.read`). Each tile is rendered from that
in-memory buffer: the map from tile pixels to buffer pixels is fitted per tile by an affine
(exact CRS transforms on a 3 x 3 lattice) and resampled bilinearly on uint8 by OpenCV, with
GDAL's warper for a tile whose map is not affine to within AFFINE_TOLERANCE_PX (:mod:`.warp`).
A naive cutter reads and resamples the full-resolution window of every tile separately;
neighbouring tiles overlap many times over at a 20 m spacing, so that work is repeated many
times (see benchmarks/bench_cut.py, which also prints where the time goes, against the floor of
decoding once and encoding once).

Parallel runs (``--workers N``, :mod:`.run`, and the tasks of ``--dask``, :mod:`.dask`) share
one partition of the chunks into work units (:func:`.plan.work_units`); a unit that is a band of
rows of a chunk gives the very bytes the whole chunk gives, so the output never depends on the
partition.

Outputs are built in a staging directory unique to the run, beside the target, under the target's
lock, and renamed into place at the end (geotiles.outputs), so an interrupted run never leaves a
directory that looks finished and two runs to one target never share a staging folder.

The modules: :mod:`.plan` (options, grid, chunks, work units), :mod:`.read` (windows and
decimation), :mod:`.warp` (rendering), :mod:`.encode` (image bytes), :mod:`.run` (a cut in this
process or a pool), :mod:`.index_rows` (the kept rows, world files, the index) and :mod:`.dask`
(a cut on a Dask cluster, which alone imports Dask, only when it runs).
"""

from .encode import encode_image, encode_tile
from .index_rows import TileRow, tile_path, world_file_suffix, write_world_files
from .plan import (
    CutOptions,
    Plan,
    SourcePlan,
    WorkUnit,
    check_plan,
    ground_resolution,
    plan_cut,
    work_units,
)
from .run import GDAL_CACHE_BYTES, cut, cut_chunk, finish_cut
from .warp import AFFINE_TOLERANCE_PX, opencv_matrices, render_tile, tile_affines, warp_tile

__all__ = [
    "AFFINE_TOLERANCE_PX", "GDAL_CACHE_BYTES", "CutOptions", "Plan", "SourcePlan", "TileRow",
    "WorkUnit", "check_plan", "cut", "cut_chunk", "encode_image", "encode_tile", "finish_cut",
    "ground_resolution", "opencv_matrices", "plan_cut", "render_tile", "tile_affines", "tile_path",
    "warp_tile", "work_units", "world_file_suffix", "write_world_files",
]
