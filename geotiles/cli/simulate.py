"""`geotiles simulate`: nadir UAV views of every location, rendered from an orthophoto."""

from __future__ import annotations

import re
from pathlib import Path

import click

from ..camera import DEFAULT_HFOV_DEG
from ..limits import MAX_ALTITUDE_M, MAX_VIEW_PX, MAX_VIEWS_PER_ALTITUDE
from . import options


def _altitudes(ctx, param, values):
    """Accept `--altitudes 80,90,100` and repeated `--altitudes 80 --altitudes 90`."""
    try:
        parsed = tuple(float(v) for text in values for v in re.split(r"[,\s]+", text.strip()) if v)
    except ValueError as exc:
        raise click.BadParameter(f"expected numbers such as 80,90,100 ({exc})") from exc
    if not parsed or not all(0 < v <= MAX_ALTITUDE_M for v in parsed):  # NaN fails this too
        raise click.BadParameter(f"altitudes must be positive metres, at most {MAX_ALTITUDE_M:g}")
    return parsed


def _size(ctx, param, value):
    found = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", value)
    if not found:
        raise click.BadParameter(f"expected WIDTHxHEIGHT such as 512x384, got {value!r}")
    size = tuple(map(int, found.groups()))
    if not all(8 <= side <= MAX_VIEW_PX for side in size):
        raise click.BadParameter(f"each side is 8 to {MAX_VIEW_PX} pixels, got {value!r}")
    return size


@click.command()
@click.argument("ortho", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--out", "directory", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Dataset directory made by `geotiles cut` (its index.gpkg gains the views).")
@click.option("--altitudes", multiple=True, default=("80,90,100",), show_default=True,
              callback=_altitudes, help="Heights above ground in metres, comma-separated.")
@click.option("--views-per-altitude", type=click.IntRange(1, MAX_VIEWS_PER_ALTITUDE), default=1, show_default=True,
              help="Views of each location at each altitude, each with its own random draws.")
@click.option("--view-px", "--size", "size", default="512x384", show_default=True, callback=_size,
              help="Image size WIDTHxHEIGHT in pixels (4:3 like most drone stills; 8 to 4096 a side).")
@click.option("--hfov", type=options.finite(0, 180, min_open=True, max_open=True),
              default=DEFAULT_HFOV_DEG, show_default=True,
              help="Horizontal field of view in degrees: a 24 mm-equivalent drone lens "
                   "(DJI Mini/Air/Mavic class, ~84 deg diagonal) on a 4:3 frame.")
@click.option("--heading", type=options.finite(), default=None,
              help="Compass bearing of the image top in degrees [default: random per view].")
@click.option("--max-tilt", type=options.finite(min=0), default=3.0, show_default=True,
              help="Largest random off-nadir tilt in degrees.")
@click.option("--jitter-m", type=options.finite(min=0), default=0.0, show_default=True,
              help="Largest random horizontal offset of the camera from the location centre.")
@click.option("--max-invalid", type=options.finite(0, 1, max_open=True), default=0.01,
              show_default=True,
              help="Skip a view when more than this share of it is off the raster or nodata.")
@click.option("--nodata", type=options.finite(), default=None,
              help="Treat this sample value as nodata where the file does not say so.")
@click.option("--epoch", default=None, help="Epoch label [default: the orthophoto's date, else its name].")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@options.workers
@options.overwrite
@options.force
@options.quiet
def simulate(ortho, directory, altitudes, views_per_altitude, size, hfov, heading, max_tilt,
             jitter_m, max_invalid, nodata, epoch, seed, workers, overwrite, force, quiet):
    """Render what a nadir UAV camera would see over every location of OUT from ORTHO."""
    from ..simulate import SimulateConfig, simulate as run_simulate

    try:
        config = SimulateConfig(
            altitudes_m=altitudes, views_per_altitude=views_per_altitude, width_px=size[0],
            height_px=size[1], hfov_deg=hfov, heading_deg=heading, max_tilt_deg=max_tilt,
            jitter_m=jitter_m, max_invalid_fraction=max_invalid, seed=seed,
        )
    except ValueError as exc:
        raise click.ClickException(str(exc)) from exc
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
