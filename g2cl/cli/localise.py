"""`g2cl localise`: the position of UAV images from a trained encoder and a dataset's gallery."""

from __future__ import annotations

from pathlib import Path

import click

from geotiles.cli import options

from .evaluate import (
    batch_size_option,
    device_option,
    gallery_split_option,
    image_size_option,
    matcher_option,
    register_config,
    register_k_option,
    register_option,
    setting_option,
)
from .gallery import engine_option, model_option



@click.command(short_help="Estimate where UAV images were taken.")
@click.argument("images", nargs=-1, required=True, type=click.Path(path_type=Path))
@model_option
@click.option("--index", "index_dir", type=click.Path(path_type=Path), default=None,
              help="Dataset directory whose satellite tiles are embedded at every call.")
@click.option("--gallery", "gallery_dir", type=click.Path(path_type=Path), default=None,
              help="A gallery from g2cl gallery build: the map is not embedded again.")
@click.option("--out", "out_file", type=click.Path(dir_okay=False, path_type=Path),
              default="localise.csv", show_default=True,
              help="One fix per image; the suffix picks the format: .csv, .geojson, .gpx, .gpkg.")
@click.option("--top-k", type=click.IntRange(min=1), default=5, show_default=True,
              help="Best-matching locations listed per image.")
@click.option("--heading", type=options.finite(), default=None,
              help="Compass bearing (deg) of the images' top edge; overrides each photo's DJI "
                   "XMP yaw.")
@click.option("--unrotated", is_flag=True,
              help="Images without a heading are north-up already: use them as they are.")
@click.option("--near", type=str, callback=options.lonlat, default=None, metavar="LON,LAT",
              help="Prior position (a last fix, an INS estimate); needs --radius and --gallery.")
@click.option("--radius", "radius_m", type=options.finite(min=0, min_open=True), default=None,
              help="Search only the tiles whose centre lies within this many metres of --near.")
@click.option("--exact", is_flag=True, help="Exact search even when the gallery has a faiss index.")
@click.option("--refine-k", type=click.IntRange(min=1), default=1, show_default=True,
              help="The estimate is the similarity-weighted mean of this many best tile centres "
                   "(1: the best tile's centre, the better estimate in our evaluations).")
@register_option
@register_k_option
@matcher_option
@engine_option
@setting_option
@gallery_split_option
@image_size_option
@batch_size_option
@device_option
@options.overwrite
@options.quiet
def localise(images, checkpoint, index_dir, gallery_dir, out_file, top_k, heading, unrotated,
             near, radius_m, exact, refine_k, register, register_k, matcher, engine, setting,
             gallery_splits, image_size, batch_size, device, overwrite, quiet):
    """Localise each IMAGE (a file, or a folder of images) against --gallery or --index.

    For every image: the estimated lon/lat (the best tile's centre), the --top-k best
    locations with their scores and a confidence (the softmax probability of the best location
    at the training temperature, see g2cl.localise). Photos with EXIF GPS also get the GPS
    position and the error of the estimate; one outside the gallery's extent gets a warning.
    A model trained north-up turns each image by its heading: its DJI XMP yaw, or --heading.
    With --register (and --index), each image is also registered against its top --register-k
    tiles: the fix is the registered position where one registered, else the retrieval
    estimate, and the stage column says which.
    """
    from geotiles.errors import InputError
    from geotiles.outputs import check_destination

    from ..fixes import check_fix_suffix, write_fixes
    from ..localise import image_files

    if (index_dir is None) == (gallery_dir is None):
        raise click.UsageError("give one of --index or --gallery")
    if (near is None) != (radius_m is None):
        raise click.UsageError("--near and --radius go together")
    if near is not None and gallery_dir is None:
        raise click.UsageError("--near needs --gallery")
    registration = register_config(register, register_k, matcher)
    if registration is not None and gallery_dir is not None:
        raise click.UsageError("--register reads the tiles' images: use it with --index")
    if gallery_dir is not None and (setting is not None or gallery_splits):
        raise click.UsageError("a gallery's tiles were chosen when it was built: --setting and "
                               "--gallery-split go with --index")
    check_destination(out_file, [*images, index_dir or gallery_dir, checkpoint],
                      overwrite=overwrite, folder=False)
    check_fix_suffix(out_file)
    paths = image_files(images)
    headings = None if heading is None else [heading] * len(paths)
    if gallery_dir is not None:
        table, warnings = _from_gallery(paths, checkpoint, gallery_dir, engine, device,
                                        image_size, headings, unrotated, near, radius_m, exact,
                                        top_k, refine_k, batch_size, quiet)
    else:
        if engine != "torch":
            raise InputError(None, "--engine onnx serves --gallery; build one with g2cl gallery build")
        table, warnings = _from_index(paths, checkpoint, index_dir, device, setting, image_size,
                                      headings, unrotated, gallery_splits, top_k, refine_k,
                                      batch_size, quiet, registration)
    write_fixes(table, out_file)
    for line in warnings:  # after the output: a failed run says one thing, its error
        click.echo(f"Warning: {line}", err=True)
    if not quiet:
        _report(table, top_k)
        click.echo(f"-> {out_file}")


def _from_index(paths, checkpoint, index_dir, device, setting, image_size, headings, unrotated,
                gallery_splits, top_k, refine_k, batch_size, quiet, registration):
    from ..localise import extent_warnings, localise as run_localise, photo_poses
    from ..queries import gallery_tiles
    from .evaluate import load_model

    encoder, config, index, device, selection, image_size = load_model(
        checkpoint, index_dir, device, setting, image_size)
    tiles = gallery_tiles(index, selection, splits=gallery_splits)
    warnings = extent_warnings(paths, photo_poses(paths), tiles.total_bounds,
                               tiles[["lon", "lat"]].to_numpy(float))
    return run_localise(
        encoder, index, paths, image_size=image_size, temperature=config.tau,
        north_up=config.north_up, headings=headings, unrotated=unrotated, selection=selection,
        gallery_splits=gallery_splits, top_k=top_k, refine_k=refine_k, batch_size=batch_size,
        device=device, progress=options.show_progress(quiet), register=registration,
    ), warnings


def _from_gallery(paths, checkpoint, gallery_dir, engine, device, image_size, headings,
                  unrotated, near, radius_m, exact, top_k, refine_k, batch_size, quiet):
    from ..gallery import read_gallery
    from ..localise import localise_in_gallery
    from ..devices import resolve_device

    gallery = read_gallery(gallery_dir)
    model = gallery.load_engine(checkpoint, engine, device=resolve_device(device),
                                image_size=image_size)
    table, warnings = localise_in_gallery(
        model, gallery, paths, headings=headings, unrotated=unrotated, near=near,
        radius_m=radius_m, use_faiss=not exact, top_k=top_k, refine_k=refine_k,
        batch_size=batch_size, progress=options.show_progress(quiet))
    return table, warnings


def _report(table, top_k):
    import pandas as pd

    for _, row in table.iterrows():
        best = ", ".join(f"{row[f'location_{k}']} {row[f'score_{k}']:.3f}"
                         for k in range(1, top_k + 1) if row[f"location_{k}"])
        line = (f"{row['image']}: lon {row['lon']:.7f} lat {row['lat']:.7f} "
                f"confidence {row['confidence']:.3f}; top locations {best}")
        if pd.notna(row["error_m"]):  # only photos with EXIF GPS have one
            line += f"; {row['error_m']:.1f} m from its GPS position"
        if "registered" in row:
            line += (f"; registered at lon {row['fix_lon']:.7f} lat {row['fix_lat']:.7f} "
                     f"({row['registered_inliers']} inliers)" if row["registered"] else
                     f"; not registered ({row['registered_failure']}): the retrieval "
                     "estimate stands")
            if pd.notna(row["fix_error_m"]):
                line += f", {row['fix_error_m']:.1f} m from its GPS position"
        click.echo(line)
