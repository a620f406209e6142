"""`geotiles photos`: add real drone photos to a dataset as UAV views."""

from __future__ import annotations

import click

from ..limits import MAX_EARTH_DISTANCE_M
from . import options


@click.command(short_help="Add drone photos (EXIF GPS, DJI XMP) to a dataset as UAV views.")
@click.argument("photo_dir", type=click.Path(file_okay=False))
@click.option(
    "--out", "dataset_dir", required=True, type=click.Path(file_okay=False),
    help="Dataset directory (made by `geotiles cut`) whose index the photos join.",
)
@click.option(
    "--max-offset", type=options.finite(0, MAX_EARTH_DISTANCE_M), default=None,
    help="Refuse a photo farther than this many metres from every location [default: the "
         "region's own extent, at least 50 m]. Nearer photos off the grid (over a map hole or "
         "past its edge: farther than twice the locations' spacing) are kept and flagged "
         "off_map.",
)
@click.option("--skip-bad", is_flag=True, help="Skip and list faulty photos instead of stopping.")
@options.overwrite
def photos(photo_dir: str, dataset_dir: str, max_offset: float | None, skip_bad: bool, overwrite: bool) -> None:
    """Add every JPEG in PHOTO_DIR to the index of --out, attached to its nearest location.

    Photos are not copied: the index stores their path relative to the dataset directory.
    """
    from ..photos import add_photos

    result = add_photos(
        photo_dir, dataset_dir, skip_bad=skip_bad, max_offset_m=max_offset, overwrite=overwrite
    )
    for message in result.skipped:
        click.echo(f"skipped: {message}", err=True)
    if result.off_map:
        click.echo(f"warning: {result.off_map} photo(s) lie farther than {result.off_map_m:.0f} m "
                   "from every location (over a hole of the map or past its edge): kept as "
                   "off_map, counted apart by g2cl evaluate", err=True)
    offsets = result.tiles["offset_m"]
    click.echo(
        f"added {len(result.tiles)} photos ({len(result.skipped)} skipped); "
        f"offset to nearest location: median {offsets.median():.1f} m, max {offsets.max():.1f} m"
    )
