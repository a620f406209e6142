"""`geotiles simulate`: nadir UAV views of every location, rendered from an orthophoto."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from ..simulate import SimulateConfig
from . import options
from .settings import pop_settings, setting_options


@click.command()
@click.argument("ortho", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--out", "directory", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Dataset directory made by `geotiles cut` (its index.gpkg gains the views).")
@setting_options(SimulateConfig, ["altitudes_m", "views_per_altitude"])
@options.view_size(SimulateConfig, "Image size WIDTHxHEIGHT in pixels (4:3 like most drone stills; "
                                   "8 to 4096 a side).")
@setting_options(SimulateConfig, ["hfov_deg", "heading_deg", "max_tilt_deg", "jitter_m", "max_invalid"])
@options.ortho_nodata
@options.epoch
@setting_options(SimulateConfig, ["seed"])
@options.workers
@options.overwrite
@options.force
@options.quiet
def simulate(ortho: Path, directory: Path, size: tuple[int, int], nodata: float | None, epoch: str | None,
             workers: int, overwrite: bool, force: bool, quiet: bool, **settings: Any) -> None:
    """Render what a nadir UAV camera would see over every location of OUT from ORTHO."""
    from ..limits import check_workers
    from ..simulate import simulate as run_simulate

    check_workers(workers, force=force)
    config = SimulateConfig(**pop_settings(SimulateConfig, settings), width_px=size[0], height_px=size[1])
    report = run_simulate(
        ortho, directory, config, nodata=nodata, epoch=epoch, overwrite=overwrite, force=force,
        workers=workers, progress=options.show_progress(quiet),
    )
    click.echo(
        f"{report.views_written} views written to {report.output_dir}; "
        f"{report.views_skipped} skipped (off the orthophoto or on nodata); "
        f"{report.locations_uncovered} of "
        f"{report.locations_covered + report.locations_uncovered} locations not covered",
        err=True,
    )
