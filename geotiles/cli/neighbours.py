"""`geotiles neighbours`: store each location's k nearest locations in the index."""

from __future__ import annotations

from pathlib import Path

import click

from . import options


@click.command()
@click.argument("directory", type=click.Path(file_okay=False, path_type=Path))
@click.option("-k", "--k", "k", type=click.IntRange(min=1), required=True,
              help="Neighbours per location.")
@options.quiet
def neighbours(directory: Path, k: int, quiet: bool) -> None:
    """Exact haversine k-nearest-neighbour sets of the locations of DIRECTORY/index.gpkg.

    Replaces the index's `neighbours` layer and records k in its metadata.
    """
    import numpy as np

    from ..neighbours import compute_neighbours

    sets = compute_neighbours(directory, k)
    if not quiet:
        nearest = sets["distance_m_1"].to_numpy()
        click.echo(f"{len(nearest)} locations, k={k}; nearest neighbour median "
                   f"{np.median(nearest):.2f} m, max {nearest.max():.2f} m")
