"""Options shared by several commands, defined once."""

from __future__ import annotations

import dataclasses
import math
import re
import sys
from collections.abc import Callable
from typing import Any

import click

from ..settings import specs

quiet = click.option("-q", "--quiet", is_flag=True, help="No progress bar.")
overwrite = click.option(
    "--overwrite", is_flag=True, help="Replace an existing output instead of refusing."
)
workers = click.option(
    "--workers", type=click.IntRange(min=1), default=1, show_default=True,
    help="Worker processes (more than this machine's cores only with --force).",
)


def show_progress(quiet_flag: bool) -> bool:
    """Progress bars go to stderr, and only when a person is watching it."""
    return not quiet_flag and sys.stderr.isatty()


class FiniteFloat(click.FloatRange):
    """A float option that also refuses NaN and infinity (click's FloatRange lets NaN through)."""

    name = "float"

    def _describe_range(self) -> str:
        return "finite" if self.min is None and self.max is None else super()._describe_range()

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> float:
        # Finite first: "inf is not a finite number" says more than "inf is not in 0<x<=10".
        number = click.FLOAT.convert(value, param, ctx)
        if not math.isfinite(number):
            self.fail(f"{value!r} is not a finite number", param, ctx)
        return super().convert(number, param, ctx)


def finite(min: float | None = None, max: float | None = None, *, min_open: bool = False,
           max_open: bool = False) -> FiniteFloat:
    """A finite float option type, in the range given."""
    return FiniteFloat(min, max, min_open=min_open, max_open=max_open)


def lonlat(ctx: click.Context, param: click.Parameter, value: str | None) -> tuple[float, float] | None:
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


ortho_nodata = click.option(
    "--nodata", type=finite(), default=None,
    help="Treat this sample value as nodata where the file does not say so.",
)
epoch = click.option(
    "--epoch", default=None, help="Epoch label [default: the orthophoto's date, else its name].",
)
force = click.option(
    "--force", is_flag=True,
    help="Go ahead although the plan is past the sane size or the estimated free disk, or "
         "asks for more worker processes than this machine has cores.",
)


class Command(click.Command):
    """A command whose library errors are worded in its own flags: an InputError that names
    Python arguments (``{name}`` placeholders, :meth:`geotiles.errors.InputError.worded`) names
    this command's options of the same names instead."""

    def invoke(self, ctx: click.Context) -> Any:
        from ..errors import InputError

        try:
            return super().invoke(ctx)
        except InputError as exc:
            raise exc.worded(flag_words(self)) from None


def flag_words(command: click.Command) -> dict[str, str]:
    """Each option of ``command`` by its parameter name: its first flag, with its metavar
    where the option declares one (``--heading DEG``)."""
    return {param.name: " ".join(filter(None, (param.opts[0], param.metavar)))
            for param in command.params if isinstance(param, click.Option) and param.opts}


def view_size(cls: type, help: str) -> Callable:
    """``--view-px WIDTHxHEIGHT`` (once ``--size``): the ``width_px`` and ``height_px`` of the
    settings dataclass ``cls``, with their defaults and their range, as a (width, height) tuple."""
    defaults = {field.name: field.default for field in dataclasses.fields(cls)}
    side = specs(cls)["width_px"]

    def parse(ctx, param, value):
        found = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", value)
        if not found:
            raise click.BadParameter(f"expected WIDTHxHEIGHT such as 512x384, got {value!r}")
        size = tuple(map(int, found.groups()))
        if not all(side.admits(length) for length in size):
            raise click.BadParameter(f"each side is {side.describe_range()} pixels, got {value!r}")
        return size

    return click.option("--view-px", "--size", "size", default=f"{defaults['width_px']}x{defaults['height_px']}",
                        show_default=True, callback=parse, help=help)
