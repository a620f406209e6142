"""`geotiles cut`: rasters to multi-scale tiles and an index."""

from __future__ import annotations

import click

from ..limits import MAX_SCALES, MAX_TILE_PX
from . import options


@click.command(short_help="Cut rasters into multi-scale tiles and index them.")
@click.argument("rasters", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option("--out", "out", required=True, type=click.Path(file_okay=False), help="Output dataset directory.")
@click.option("--scales", type=click.IntRange(1, MAX_SCALES), default=3, show_default=True, help="Number of scales.")
@click.option("--spacing", type=options.finite(min=0, min_open=True), default=20.0, show_default=True,
              help="Ground distance between neighbouring locations, metres (DenseUAV: 20).")
@click.option("--size", type=options.finite(min=0, min_open=True), default=100.0, show_default=True,
              help="Ground footprint of the smallest scale, metres.")
@click.option("--scale-ratio", type=options.finite(min=0, min_open=True), default=1.2, show_default=True,
              help="Footprint of scale s is size * ratio**s (DenseUAV's 640:768:896 px crops: 1.2).")
@click.option("--tile-px", type=click.IntRange(8, MAX_TILE_PX), default=256, show_default=True,
              help=f"Output image side, pixels (8 to {MAX_TILE_PX}).")
@click.option("--nodata", type=options.finite(), default=None,
              help="Sample value that marks empty areas in files that carry no nodata tag (e.g. 0).")
@click.option("--max-nodata", type=options.finite(0, 1), default=0.01, show_default=True,
              help="Skip a tile whose invalid share exceeds this fraction.")
@click.option("--format", "image_format", type=click.Choice(["jpg", "png"]), default="jpg", show_default=True)
@click.option("--quality", type=click.IntRange(1, 100), default=95, show_default=True, help="JPEG quality.")
@click.option("--world-files", is_flag=True,
              help="Write a world file and a .aux.xml (the CRS) beside each tile, so that GDAL "
                   "and QGIS open it georeferenced.")
@options.workers
@click.option("--dask", "dask", metavar="ADDRESS|local[:N]", default=None,
              help="Run the chunks as tasks of a Dask cluster: a scheduler's address, or a local "
                   "cluster of N worker processes (local: one per core). Every worker must be "
                   "able to read the inputs and the output's folder.")
@options.overwrite
@options.force
@options.quiet
def cut(rasters, out, scales, spacing, size, scale_ratio, tile_px, nodata, max_nodata, image_format,
        quality, world_files, workers, dask, overwrite, force, quiet):
    """Cut RASTERS (epochs of one area, any CRS) into north-up tiles around a shared grid.

    Writes images under OUT and OUT/index.gpkg with the layers `locations` and `tiles`. A plan
    of more than 20 million tiles, or larger than the free disk, stops before it starts
    (--force lets it go ahead).
    """
    from ..cut import CutOptions, cut as run_cut
    from ..index import read_index

    cut_options = CutOptions(scales=scales, spacing=spacing, size=size, scale_ratio=scale_ratio,
                             tile_px=tile_px, nodata=nodata, max_nodata=max_nodata,
                             image_format=image_format, quality=quality, world_files=world_files)
    try:
        cut_options.check()
    except ValueError as exc:
        raise click.ClickException(str(exc)) from exc
    if dask is not None and workers != 1:
        raise click.ClickException("--workers and --dask exclude each other (a Dask cluster has its own workers)")
    if dask is not None:
        from ..cut_dask import cut_on_dask  # Dask is imported only for a cut that asks for it

        path = cut_on_dask(rasters, out, cut_options, dask=dask, overwrite=overwrite, force=force,
                           progress=options.show_progress(quiet))
    else:
        path = run_cut(rasters, out, cut_options, workers=workers, overwrite=overwrite, force=force,
                       progress=options.show_progress(quiet))
    index = read_index(path)
    if not quiet:
        click.echo(f"{path}: {len(index.locations)} locations, {len(index.tiles)} tiles", err=True)
