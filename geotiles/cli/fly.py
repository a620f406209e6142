"""`geotiles fly`: ordered UAV views along simulated flights (lawnmower surveys, random paths)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from ..flight import FlightConfig
from . import options
from .settings import pop_settings, setting_options


@click.command(short_help="Render simulated flights: ordered UAV views along a path.")
@click.argument("ortho", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--out", "directory", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Dataset directory made by `geotiles cut` (its index.gpkg gains the frames).")
@setting_options(FlightConfig, ["pattern", "flights", "legs", "leg_length_m", "leg_spacing_m",
                                "leg_direction_deg", "frames", "turn_sigma_deg", "speed_m_s",
                                "frame_interval_s", "altitude_m", "altitude_noise_m", "max_crab_deg",
                                "max_tilt_deg"])
@options.view_size(FlightConfig, "Image size WIDTHxHEIGHT in pixels.")
@setting_options(FlightConfig, ["hfov_deg", "max_invalid", "split", "off_map_m"])
@options.ortho_nodata
@options.epoch
@setting_options(FlightConfig, ["compass_offset_deg", "compass_noise_deg", "compass_flip_every",
                                "compass_flip_probability"])
@setting_options(FlightConfig, ["seed"])
@options.overwrite
@options.force
def fly(ortho: Path, directory: Path, size: tuple[int, int], nodata: float | None, epoch: str | None,
        overwrite: bool, force: bool, **settings: Any) -> None:
    """Render FLIGHTS flights over the dataset OUT from ORTHO and index their frames.

    A survey wider than the dataset's locations stops before anything is drawn; so does a plan
    of more than 100,000 frames a flight or 1,000,000 in all (a lawnmower has its path length
    / (--speed x --interval) frames), or larger than the free disk, unless --force.

    The compass faults (--compass-offset, --compass-noise, --compass-flip-every,
    --compass-flip-probability) change only the heading the frames report (the index's
    compass_deg, which track and evaluate take as the heading prior); their truth keeps the
    real one. --off-map lets frames cross ground the map does not cover (ORTHO shows it, the
    dataset's tiles do not): such frames are flagged off_map, and track and evaluate count how
    they were answered apart.
    """
    from ..flight import fly as run_fly

    config = FlightConfig(**pop_settings(FlightConfig, settings), width_px=size[0], height_px=size[1])
    report = run_fly(ortho, directory, config, nodata=nodata, epoch=epoch, overwrite=overwrite,
                     force=force)
    click.echo(f"{report.flights} flight(s), {report.frames} frames written to "
               f"{report.output_dir}", err=True)
