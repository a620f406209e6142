"""`geotiles degrade`: the "satellite version" of an orthophoto (the mirror of `simulate`)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import click

from ..degrade import DegradeSettings
from . import options
from .settings import pop_settings, setting_options


def _levels(ctx, param, value):
    """Callback of ``--levels BLACK,WHITE``: two finite numbers."""
    try:
        numbers = tuple(float(part) for part in value.split(","))
    except ValueError:
        numbers = ()
    if len(numbers) != 2 or not all(math.isfinite(n) for n in numbers):
        raise click.BadParameter(f"{value!r} is not BLACK,WHITE output levels in 0..1", param=param)
    if not numbers[0] < numbers[1]:
        raise click.BadParameter(f"{value!r}: the black level must be below the white level",
                                 param=param)
    return numbers


@click.command(short_help="Make a coarser, differently processed 'satellite' raster of an orthophoto.")
@click.argument("ortho", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--out", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Output GeoTIFF (tiled, deflate, RGB, nodata 0).")
@setting_options(DegradeSettings, ["gsd_m", "crs", "blur_sigma_px", "saturation", "white_balance",
                                   "gamma"])
@click.option("--levels", default=f"{DegradeSettings.black_level:g},{DegradeSettings.white_level:g}",
              show_default=True, callback=_levels,
              help="Output BLACK,WHITE levels in 0..1: lifted blacks and lowered whites (haze).")
@setting_options(DegradeSettings, ["noise_sigma"])
@click.option("--jpeg-quality", type=click.IntRange(0, 100), default=DegradeSettings.jpeg_quality,
              show_default=True,
              help="Quality of a JPEG round trip of the pixels (the output stays lossless); 0: none.")
@setting_options(DegradeSettings, ["shift_m"])
@click.option("--nodata", type=options.finite(), default=None,
              help="Sample value that marks empty areas in a file with no nodata tag (e.g. 0).")
@setting_options(DegradeSettings, ["seed"])
@options.overwrite
@options.quiet
def degrade(ortho: Path, out: Path, levels: tuple[float, float], jpeg_quality: int, nodata: float | None,
            overwrite: bool, quiet: bool, **settings: Any) -> None:
    """Write a satellite version of ORTHO to OUT: resampled (area average) to --gsd in --crs,
    blurred, recoloured, noisy, JPEG round-tripped and shifted by --shift.

    Processed block by block (bounded memory); empty areas of ORTHO (nodata, alpha, masks)
    stay empty in OUT. 16-bit input is scaled to 8 bits as `geotiles cut` does.
    """
    from ..degrade import degrade as run_degrade

    settings = DegradeSettings(**pop_settings(DegradeSettings, settings), black_level=levels[0],
                               white_level=levels[1], jpeg_quality=jpeg_quality or None)
    report = run_degrade(ortho, out, settings, nodata=nodata, overwrite=overwrite,
                         progress=options.show_progress(quiet))
    if not quiet:
        click.echo(f"{report.path}: {report.width} x {report.height} px in {report.crs}, "
                   f"{report.valid_fraction:.0%} valid", err=True)
