"""The `geotiles` command line: a thin layer over the library modules.

Each command lives in its own module and is imported only when it runs, so `geotiles --help`
stays fast and a command's heavy imports are paid only by that command.
"""

from __future__ import annotations

import importlib

import click

from ..errors import InputError

# command name -> "module:attribute"; each module defines one click command.
COMMANDS = {
    "cut": "geotiles.cli.cut:cut",
    "neighbours": "geotiles.cli.neighbours:neighbours",
    "info": "geotiles.cli.info:info",
    "photos": "geotiles.cli.photos:photos",
    "import-denseuav": "geotiles.cli.import_denseuav:import_denseuav",
    "split": "geotiles.cli.split:split",
    "simulate": "geotiles.cli.simulate:simulate",
    "fly": "geotiles.cli.fly:fly",
}


class LazyGroup(click.Group):
    """Loads a command's module on demand and turns InputError into a one-line error (exit 1)."""

    def __init__(self, *args, commands_spec: dict[str, str], **kwargs):
        super().__init__(*args, **kwargs)
        self.commands_spec = commands_spec

    def list_commands(self, ctx):
        return sorted(self.commands_spec)

    def get_command(self, ctx, name):
        spec = self.commands_spec.get(name)
        if spec is None:
            return None
        module, attribute = spec.split(":")
        return getattr(importlib.import_module(module), attribute)

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except InputError as exc:
            raise click.ClickException(str(exc)) from exc


@click.group(cls=LazyGroup, commands_spec=COMMANDS)
@click.version_option(package_name="geotiles-g2cl")
def main():
    """Cut georeferenced rasters into multi-scale tiles and index them for UAV self-positioning."""
