"""`geotiles split`: spatial-block train/test split with a buffer, written into the index."""

from __future__ import annotations

import click

from ..limits import MAX_GROUND_M, MAX_SEED
from . import options


@click.command(short_help="Split locations into train/test by spatial blocks with a buffer.")
@click.argument("directory", type=click.Path(file_okay=False))
@click.option(
    "--test-fraction", type=options.finite(0, 1, min_open=True, max_open=True), required=True,
    help="Share of all locations to put in test (whole blocks, so approximately).",
)
@click.option(
    "--buffer", "buffer_m", type=options.finite(0, MAX_GROUND_M), required=True,
    help="Metres: other locations whose centre is closer than this to a test centre are set "
    "aside as 'buffer' (neither train nor query).",
)
@click.option(
    "--block", "block_m", type=options.finite(0, MAX_GROUND_M, min_open=True), default=None,
    help="Side of the square blocks in metres [default: a fifth of the region's longest "
    "side, at least the buffer].",
)
@click.option(
    "--val-fraction", type=options.finite(0, 1, max_open=True), default=0.0, show_default=True,
    help="Share of all locations to put in 'val' blocks, apart from test and train by the "
    "buffer: the queries g2cl train validates on (best.pt), never the test views.",
)
@click.option("--seed", type=click.IntRange(0, MAX_SEED), default=0, show_default=True,
              help="Which blocks go to test.")
@options.overwrite
def split(directory: str, test_fraction: float, buffer_m: float, block_m: float | None, val_fraction: float,
          seed: int, overwrite: bool) -> None:
    """Write locations.split ('train' / 'test' / 'buffer' / 'val') into the index in DIRECTORY."""
    from ..split import split_dataset

    report = split_dataset(
        directory, test_fraction=test_fraction, buffer_m=buffer_m, seed=seed, block_m=block_m,
        overwrite=overwrite, val_fraction=val_fraction,
    )
    click.echo(
        f"{report.train} train, {report.test} test ({report.test_fraction:.1%}), "
        + (f"{report.val} val, " if report.val else "")
        + f"{report.buffer} buffer; {report.block_m:.1f} m blocks, {report.buffer_m:g} m buffer"
    )
    if report.overlap_pairs:
        click.echo(
            f"warning: {report.overlap_pairs} test/train footprint pairs still overlap, "
            f"{report.overlap_area_m2:.0f} m2 ({report.overlap_share:.1%} of the test area); "
            f"a buffer of {report.buffer_for_no_overlap_m:.1f} m leaves none"
        )
    else:
        click.echo("no test footprint overlaps a training footprint")
