"""`geotiles info`: what an index holds, in a few lines a person can read."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import click
import pandas as pd

if TYPE_CHECKING:
    from ..index import Index


def _counts(series: pd.Series) -> str:
    counts = series.replace("", "(unassigned)").value_counts(sort=False).sort_index()
    return ", ".join(f"{name} {count}" for name, count in counts.items())


def _stats(values: pd.Series) -> str:
    return (f"min {values.min():.2f}, median {values.median():.2f}, "
            f"mean {values.mean():.2f}, max {values.max():.2f}")


def _tile_groups(tiles: pd.DataFrame) -> list[str]:
    """One line per platform / scale / epoch (/ altitude for UAV views) with its tile count."""
    lines = []
    keyed = tiles.assign(
        scale=tiles["scale"].astype("string").fillna("-"),
        altitude=tiles["altitude_m"].map(lambda a: "-" if pd.isna(a) else f"{a:g} m"),
    )
    groups = keyed.groupby(["platform", "scale", "epoch", "altitude"], sort=True).size()
    for (platform, scale, epoch, altitude), count in groups.items():
        line = f"  {platform}  scale {scale}  epoch {epoch or '-'}"
        if platform == "uav":
            line += f"  altitude {altitude}"
        lines.append(f"{line}: {count}")
    return lines


def describe_index(index: Index) -> list[str]:
    """The summary lines of an :class:`geotiles.index.Index`."""
    locations = index.locations
    lines = [f"index: {index.root}", f"locations: {len(locations)}"]
    if len(locations):
        lines.append(f"splits: {_counts(locations['split'])}")
        lines.append(f"bounds: lon {locations['lon'].min():.6f} .. {locations['lon'].max():.6f}, "
                     f"lat {locations['lat'].min():.6f} .. {locations['lat'].max():.6f}")
    lines.append(f"tiles: {len(index.tiles)}" +
                 (f" ({_counts(index.tiles['platform'])})" if len(index.tiles) else ""))
    lines += _tile_groups(index.tiles)
    table = index.neighbours
    if table is None or table.empty:
        lines.append("neighbours: none")
    else:
        k = int(table["rank"].max())
        lines.append(f"neighbours: k={k}, {len(table)} rows")
        for rank in sorted({1, k}):
            lines.append(f"  rank {rank} distance_m: "
                         f"{_stats(table.loc[table['rank'] == rank, 'distance_m'])}")
    lines.append(f"metadata: {', '.join(sorted(index.meta)) or 'none'}")
    return lines


@click.command()
@click.argument("directory", type=click.Path(file_okay=False, path_type=Path))
def info(directory: Path) -> None:
    """Summarise DIRECTORY/index.gpkg: locations, tiles, splits, neighbours, bounds, metadata."""
    from ..index import read_index

    # A summary of counts and positions: no footprint is decoded.
    click.echo("\n".join(describe_index(read_index(directory, geometry=False))))
