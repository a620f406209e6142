"""`g2cl localise`: the position of UAV images from a trained encoder and a dataset's gallery."""

from __future__ import annotations

from pathlib import Path

import click

from geotiles.cli import options

from .evaluate import (
    batch_size_option,
    checkpoint_option,
    device_option,
    gallery_split_option,
    image_size_option,
    index_option,
    load_model,
    matcher_option,
    refine_k_option,
    register_config,
    register_k_option,
    register_option,
    setting_option,
)


@click.command(short_help="Estimate where UAV images were taken.")
@click.argument("images", nargs=-1, required=True, type=click.Path(path_type=Path))
@checkpoint_option
@index_option
@click.option("--out", "out_file", type=click.Path(dir_okay=False, path_type=Path),
              default="localise.csv", show_default=True, help="CSV with one row per image.")
@click.option("--top-k", type=click.IntRange(min=1), default=5, show_default=True,
              help="Best-matching locations listed per image.")
@click.option("--heading", type=options.finite(), default=None,
              help="Compass bearing (deg) of the images' top edge, for images without DJI XMP yaw.")
@refine_k_option
@register_option
@register_k_option
@matcher_option
@setting_option
@gallery_split_option
@image_size_option
@batch_size_option
@device_option
@options.overwrite
@options.quiet
def localise(images, checkpoint, index_dir, out_file, top_k, heading, refine_k, register,
             register_k, matcher, setting, gallery_splits, image_size, batch_size, device,
             overwrite, quiet):
    """Localise each IMAGE against the satellite tiles of --index.

    For every image: the estimated lon/lat, the --top-k best locations with their scores and
    a confidence (the softmax probability of the best location at the training temperature,
    see g2cl.localise). Photos with EXIF GPS (real drone photos) also get the GPS position and
    the error of the estimate. A model trained north-up turns each image by its heading: the
    DJI XMP yaw, or --heading. With --register, each image is also registered against its
    top --register-k tiles: the fix is the registered position where one registered, else the
    retrieval estimate, and the fix_source column says which.
    """
    import pandas as pd

    from geotiles.outputs import check_destination

    from ..export import staged_outputs, write_csv
    from ..localise import localise as run_localise

    registration = register_config(register, register_k, matcher)
    check_destination(out_file, [*images, index_dir, checkpoint], overwrite=overwrite, folder=False)
    encoder, config, index, device, setting, image_size = load_model(
        checkpoint, index_dir, device, setting, image_size)
    table = run_localise(
        encoder, index, images, image_size=image_size, temperature=config.tau,
        north_up=config.north_up, headings=None if heading is None else [heading] * len(images),
        setting=setting,
        gallery_splits=gallery_splits, top_k=top_k, refine_k=refine_k, batch_size=batch_size,
        device=device, progress=options.show_progress(quiet), register=registration,
    )
    out_file.parent.mkdir(parents=True, exist_ok=True)
    with staged_outputs(out_file.parent) as stage:
        write_csv(table, stage(out_file.name))
    if not quiet:
        for _, row in table.iterrows():
            best = ", ".join(f"{row[f'location_{k}']} {row[f'score_{k}']:.3f}"
                             for k in range(1, top_k + 1) if row[f"location_{k}"])
            line = (f"{row['image']}: lon {row['lon']:.7f} lat {row['lat']:.7f} "
                    f"confidence {row['confidence']:.3f}; top locations {best}")
            if pd.notna(row["error_m"]):  # only photos with EXIF GPS have one
                line += f"; {row['error_m']:.1f} m from its GPS position"
            if registration is not None:
                line += (f"; registered at lon {row['fix_lon']:.7f} lat {row['fix_lat']:.7f} "
                         f"({row['registered_inliers']} inliers)" if row["registered"] else
                         f"; not registered ({row['registered_failure']}): the retrieval "
                         "estimate stands")
                if pd.notna(row["fix_error_m"]):
                    line += f", {row['fix_error_m']:.1f} m from its GPS position"
            click.echo(line)
        click.echo(f"-> {out_file}")
