"""`geotiles merge`: several regions' datasets as one index, for training one model on all."""

from __future__ import annotations

import click

from . import options


@click.command(short_help="Merge several regions' datasets into one index (no image is copied).")
@click.argument("datasets", nargs=-1, required=True, type=click.Path(file_okay=True))
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Dataset directory of the merged index.gpkg (created if missing).")
@click.option("--names", default=None,
              help="Comma-separated region names, one per dataset [default: each dataset "
                   "folder's name, or its run folder's for RUN/data].")
@options.overwrite
def merge(datasets: tuple[str, ...], out_dir: str, names: str | None, overwrite: bool) -> None:
    """Merge DATASETS (folders of index.gpkg, each with neighbours and a split) into --out.

    Ids become REGION:ID, neighbour sets stay inside their region, and tiles point into the
    source datasets, which must stay where they are."""
    from ..merge import merge_indexes

    report = merge_indexes(list(datasets), out_dir, overwrite=overwrite,
                           names=None if names is None else [n.strip() for n in names.split(",")])
    for region in report.regions:
        click.echo(f"{region['name']}: {region['locations']} locations, {region['tiles']} tiles "
                   f"from {region['source']}")
    click.echo(f"wrote {report.path}")
