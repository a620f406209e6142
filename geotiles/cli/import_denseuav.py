"""`geotiles import-denseuav`: index a DenseUAV tree in place."""

from __future__ import annotations

import click

from . import options


@click.command("import-denseuav", short_help="Index a DenseUAV tree without copying images.")
@click.argument("root", type=click.Path(file_okay=False))
@click.option(
    "--out", "out_dir", required=True, type=click.Path(file_okay=False),
    help="Dataset directory to write index.gpkg into (created if missing).",
)
@click.option(
    "--setting", type=click.IntRange(1, 6), default=None,
    help="Keep only the satellite images of this setting of the paper's Table 1 "
    "(1-3: small/middle/big scale, both epochs; 4: all scales of 2022; 5: all; "
    "6: big scale of 2022). Default: all.",
)
@click.option("--skip-bad", is_flag=True, help="Skip and list faulty lines and locations.")
@options.overwrite
def import_denseuav(root: str, out_dir: str, setting: int | None, skip_bad: bool, overwrite: bool) -> None:
    """Read the DenseUAV tree at ROOT into an index in --out; image paths point into ROOT."""
    from ..denseuav import import_denseuav as run_import

    result = run_import(root, out_dir, setting=setting, skip_bad=skip_bad, overwrite=overwrite)
    for message in result.skipped:
        click.echo(f"skipped: {message}", err=True)
    counts = result.locations["split"].value_counts()
    platforms = result.tiles["platform"].value_counts()
    click.echo(
        f"{len(result.locations)} locations ({counts.get('train', 0)} train, "
        f"{counts.get('test', 0)} test), {platforms.get('satellite', 0)} satellite and "
        f"{platforms.get('uav', 0)} UAV images; {len(result.skipped)} faults skipped"
    )
