"""`geotiles degrade`: the "satellite version" of an orthophoto (the mirror of `simulate`)."""

from __future__ import annotations

import math
from pathlib import Path

import click

from . import options


def _numbers(count: int, what: str):
    """Callback of an option given as ``count`` comma-separated finite numbers."""

    def parse(ctx, param, value):
        try:
            numbers = tuple(float(part) for part in value.split(","))
        except ValueError:
            numbers = ()
        if len(numbers) != count or not all(math.isfinite(n) for n in numbers):
            raise click.BadParameter(f"{value!r} is not {what}", param=param)
        return numbers

    return parse


@click.command(short_help="Make a coarser, differently processed 'satellite' raster of an orthophoto.")
@click.argument("ortho", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--out", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Output GeoTIFF (tiled, deflate, RGB, nodata 0).")
@click.option("--gsd", type=options.finite(min=0, min_open=True), default=0.5, show_default=True,
              help="Ground metres per output pixel (converted to the CRS's units at the centre).")
@click.option("--crs", default="utm", show_default=True,
              help="Output CRS: 'utm' (the zone of the centre) or any CRS PROJ knows, e.g. EPSG:3857.")
@click.option("--blur", type=options.finite(min=0), default=0.8, show_default=True,
              help="Gaussian blur sigma in output pixels (optics, atmosphere); 0: none.")
@click.option("--saturation", type=options.finite(min=0), default=0.75, show_default=True,
              help="Colour saturation factor (1: unchanged, 0: grey).")
@click.option("--white-balance", default="0.94,0.98,1.06", show_default=True,
              callback=_numbers(3, "three gains R,G,B"), help="Gains R,G,B (this default: cooler).")
@click.option("--gamma", type=options.finite(min=0, min_open=True), default=1.15, show_default=True,
              help="Tone-curve exponent (> 1 darkens the mid-tones).")
@click.option("--levels", default="0.08,0.93", show_default=True,
              callback=_numbers(2, "BLACK,WHITE output levels in 0..1"),
              help="Output BLACK,WHITE levels in 0..1: lifted blacks and lowered whites (haze).")
@click.option("--noise", type=options.finite(min=0), default=3.0, show_default=True,
              help="Gaussian noise sigma on the 0..255 scale; 0: none.")
@click.option("--jpeg-quality", type=click.IntRange(0, 100), default=50, show_default=True,
              help="Quality of a JPEG round trip of the pixels (the output stays lossless); 0: none.")
@click.option("--shift", default="0,0", show_default=True, callback=_numbers(2, "EAST,NORTH metres"),
              help="EAST,NORTH ground metres the image is moved by against its true place "
                   "(a co-registration error).")
@click.option("--nodata", type=options.finite(), default=None,
              help="Sample value that marks empty areas in a file with no nodata tag (e.g. 0).")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="Seed of the noise: the same seed gives the same bytes.")
@options.overwrite
@options.quiet
def degrade(ortho, out, gsd, crs, blur, saturation, white_balance, gamma, levels, noise,
            jpeg_quality, shift, nodata, seed, overwrite, quiet):
    """Write a satellite version of ORTHO to OUT: resampled (area average) to --gsd in --crs,
    blurred, recoloured, noisy, JPEG round-tripped and shifted by --shift.

    Processed block by block (bounded memory); empty areas of ORTHO (nodata, alpha, masks)
    stay empty in OUT. 16-bit input is scaled to 8 bits as `geotiles cut` does.
    """
    from ..degrade import DegradeSettings, degrade as run_degrade

    try:
        settings = DegradeSettings(
            gsd_m=gsd, crs=crs, blur_sigma_px=blur, saturation=saturation,
            white_balance=white_balance, gamma=gamma, black_level=levels[0],
            white_level=levels[1], noise_sigma=noise, jpeg_quality=jpeg_quality or None,
            shift_m=shift, seed=seed)
    except ValueError as exc:
        raise click.ClickException(str(exc)) from exc
    report = run_degrade(ortho, out, settings, nodata=nodata, overwrite=overwrite,
                         progress=options.show_progress(quiet))
    if not quiet:
        click.echo(f"{report.path}: {report.width} x {report.height} px in {report.crs}, "
                   f"{report.valid_fraction:.0%} valid", err=True)
