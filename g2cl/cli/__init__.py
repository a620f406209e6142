"""The `g2cl` command line: train, evaluate, localise, track, export an encoder, build a
gallery; a thin layer over the library."""

from __future__ import annotations

import click

from geotiles.cli import LazyGroup

COMMANDS = {
    "train": "g2cl.cli.train:train",
    "evaluate": "g2cl.cli.evaluate:evaluate",
    "localise": "g2cl.cli.localise:localise",
    "track": "g2cl.cli.track:track",
    "export": "g2cl.cli.export:export",
    "gallery": "g2cl.cli.gallery:gallery",
}


@click.group(cls=LazyGroup, commands_spec=COMMANDS)
@click.version_option(package_name="geotiles-g2cl")
def main() -> None:
    """Train and evaluate G2CL encoders for UAV self-positioning on geotiles datasets."""
