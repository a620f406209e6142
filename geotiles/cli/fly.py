"""`geotiles fly`: ordered UAV views along simulated flights (lawnmower surveys, random paths)."""

from __future__ import annotations

from pathlib import Path

import click

from ..camera import DEFAULT_HFOV_DEG
from . import options
from .simulate import _size


@click.command(short_help="Render simulated flights: ordered UAV views along a path.")
@click.argument("ortho", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--out", "directory", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Dataset directory made by `geotiles cut` (its index.gpkg gains the frames).")
@click.option("--pattern", type=click.Choice(["lawnmower", "random"]), default="lawnmower",
              show_default=True, help="A back-and-forth survey or a smooth random path.")
@click.option("--flights", type=click.IntRange(min=1), default=1, show_default=True)
@click.option("--legs", type=click.IntRange(min=1), default=3, show_default=True,
              help="Lawnmower: parallel legs.")
@click.option("--leg-length", type=options.finite(min=0, min_open=True), default=100.0,
              show_default=True, help="Lawnmower: metres per leg.")
@click.option("--leg-spacing", type=options.finite(min=0), default=25.0, show_default=True,
              help="Lawnmower: metres between legs.")
@click.option("--leg-direction", type=options.finite(), default=None,
              help="Lawnmower: compass bearing of the first leg [default: random per flight].")
@click.option("--frames", type=click.IntRange(min=2), default=30, show_default=True,
              help="Random path: frames per flight.")
@click.option("--turn-sigma", type=options.finite(min=0), default=10.0, show_default=True,
              help="Random path: course random walk, degrees per square-root second.")
@click.option("--speed", type=options.finite(min=0, min_open=True), default=5.0,
              show_default=True, help="Ground speed in m/s.")
@click.option("--interval", type=options.finite(min=0, min_open=True), default=2.0,
              show_default=True, help="Seconds between frames.")
@click.option("--altitude", type=options.finite(min=0, min_open=True), default=90.0,
              show_default=True, help="Height above ground in metres.")
@click.option("--altitude-noise", type=options.finite(min=0), default=2.0, show_default=True,
              help="Standard deviation of the height, metres per frame.")
@click.option("--max-crab", type=options.finite(min=0), default=5.0, show_default=True,
              help="Largest crab angle (heading minus course) in degrees, one per flight.")
@click.option("--max-tilt", type=options.finite(min=0), default=3.0, show_default=True,
              help="Largest random off-nadir tilt in degrees.")
@click.option("--view-px", "--size", "size", default="256x192", show_default=True, callback=_size,
              help="Image size WIDTHxHEIGHT in pixels.")
@click.option("--hfov", type=options.finite(0, 180, min_open=True, max_open=True),
              default=DEFAULT_HFOV_DEG, show_default=True, help="Horizontal field of view (deg).")
@click.option("--max-invalid", type=options.finite(0, 1, max_open=True), default=0.01,
              show_default=True, help="Redraw a flight whose frame has more of this share off "
                                      "the orthophoto or on nodata.")
@click.option("--split", default=None,
              help="Keep every frame over locations of this split (e.g. test).")
@click.option("--nodata", type=options.finite(), default=None,
              help="Treat this sample value as nodata where the file does not say so.")
@click.option("--epoch", default=None, help="Epoch label [default: the orthophoto's date, else its name].")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@options.overwrite
def fly(ortho, directory, pattern, flights, legs, leg_length, leg_spacing, leg_direction, frames,
        turn_sigma, speed, interval, altitude, altitude_noise, max_crab, max_tilt, size, hfov,
        max_invalid, split, nodata, epoch, seed, overwrite):
    """Render FLIGHTS flights over the dataset OUT from ORTHO and index their frames."""
    from ..flight import FlightConfig, fly as run_fly

    try:
        config = FlightConfig(
            pattern=pattern, flights=flights, legs=legs, leg_length_m=leg_length,
            leg_spacing_m=leg_spacing, leg_direction_deg=leg_direction, frames=frames,
            turn_sigma_deg=turn_sigma, speed_m_s=speed, frame_interval_s=interval,
            altitude_m=altitude, altitude_noise_m=altitude_noise, max_crab_deg=max_crab,
            max_tilt_deg=max_tilt, width_px=size[0], height_px=size[1], hfov_deg=hfov,
            max_invalid_fraction=max_invalid, split=split, seed=seed,
        )
    except ValueError as exc:
        raise click.UsageError(str(exc)) from exc
    report = run_fly(ortho, directory, config, nodata=nodata, epoch=epoch, overwrite=overwrite)
    click.echo(f"{report.flights} flight(s), {report.frames} frames written to "
               f"{report.output_dir}", err=True)
