"""Options shared by several commands, defined once."""

from __future__ import annotations

import math
import sys

import click

quiet = click.option("-q", "--quiet", is_flag=True, help="No progress bar.")
overwrite = click.option(
    "--overwrite", is_flag=True, help="Replace an existing output instead of refusing."
)
workers = click.option(
    "--workers", type=click.IntRange(min=1), default=1, show_default=True,
    help="Worker processes.",
)


def show_progress(quiet_flag: bool) -> bool:
    """Progress bars go to stderr, and only when a person is watching it."""
    return not quiet_flag and sys.stderr.isatty()


class FiniteFloat(click.FloatRange):
    """A float option that also refuses NaN and infinity (click's FloatRange lets NaN through)."""

    name = "float"

    def _describe_range(self) -> str:
        return "finite" if self.min is None and self.max is None else super()._describe_range()

    def convert(self, value, param, ctx):
        number = super().convert(value, param, ctx)
        if not math.isfinite(number):
            self.fail(f"{value!r} is not a finite number", param, ctx)
        return number


def finite(min=None, max=None, *, min_open=False, max_open=False) -> FiniteFloat:
    return FiniteFloat(min, max, min_open=min_open, max_open=max_open)


def lonlat(ctx, param, value):
    """Callback of a LON,LAT option (degrees): a (lon, lat) tuple, or None when not given."""
    if value is None:
        return None
    try:
        lon, lat = (float(part) for part in value.split(","))
    except ValueError:
        raise click.BadParameter(f"{value!r} is not LON,LAT in degrees", param=param) from None
    if not (-180 <= lon <= 180 and -90 <= lat <= 90):  # NaN fails this too
        raise click.BadParameter(f"{value!r} is not LON,LAT in degrees", param=param)
    return lon, lat


force = click.option(
    "--force", is_flag=True,
    help="Go ahead although the plan is past the sane size or the estimated free disk.",
)
