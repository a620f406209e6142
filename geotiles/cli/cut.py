"""`geotiles cut`: rasters to multi-scale tiles and an index."""

from __future__ import annotations

from typing import Any

import click

from ..cut.plan import CutOptions
from . import options
from .settings import pop_settings, setting_options


@click.command(short_help="Cut rasters into multi-scale tiles and index them.")
@click.argument("rasters", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option("--out", "out", required=True, type=click.Path(file_okay=False), help="Output dataset directory.")
@setting_options(CutOptions)
@options.workers
@click.option("--dask", "dask", metavar="ADDRESS|local[:N]", default=None,
              help="Run the chunks as tasks of a Dask cluster: a scheduler's address, or a local "
                   "cluster of N worker processes (local: one per core; more than the cores "
                   "only with --force). Every worker must be able to read the inputs and the "
                   "output's folder.")
@options.overwrite
@options.force
@options.quiet
def cut(rasters: tuple[str, ...], out: str, workers: int, dask: str | None, overwrite: bool, force: bool,
        quiet: bool, **settings: Any) -> None:
    """Cut RASTERS (epochs of one area, any CRS) into north-up tiles around a shared grid.

    Writes images under OUT and OUT/index.gpkg with the layers `locations` and `tiles`. A plan
    of more than 20 million tiles, or larger than the free disk, or of more --workers (or
    --dask local:N workers) than this machine has cores, stops before it starts (--force lets
    it go ahead).
    """
    from ..cut import cut as run_cut
    from ..index import read_index
    from ..limits import check_workers

    cut_options = CutOptions(**pop_settings(CutOptions, settings))
    if dask is not None and workers != 1:
        raise click.ClickException("--workers and --dask exclude each other (a Dask cluster has its own workers)")
    check_workers(workers, force=force)
    if dask is not None:
        from ..cut.dask import cut_on_dask  # Dask is imported only for a cut that asks for it

        path = cut_on_dask(rasters, out, cut_options, dask=dask, overwrite=overwrite, force=force,
                           progress=options.show_progress(quiet))
    else:
        path = run_cut(rasters, out, cut_options, workers=workers, overwrite=overwrite, force=force,
                       progress=options.show_progress(quiet))
    index = read_index(path)
    if not quiet:
        click.echo(f"{path}: {len(index.locations)} locations, {len(index.tiles)} tiles", err=True)
