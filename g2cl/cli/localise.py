"""`g2cl localise`: the position of UAV images from a trained encoder and a map (a dataset's tiles
or a saved gallery)."""

from __future__ import annotations

from pathlib import Path

import click

from geotiles.cli import options
from geotiles.errors import InputError
from geotiles.limits import MAX_EARTH_DISTANCE_M

from . import model_options as opts
from .maps import open_map


@click.command(cls=options.Command, short_help="Estimate where UAV images were taken.")
@click.argument("images", nargs=-1, required=True, type=click.Path(path_type=Path))
@opts.model_option(required=False, extra=opts.GALLERY_OR_BASE_DEFAULT)
@opts.index_option(required=False, help="Dataset directory whose satellite tiles are embedded at "
                                    "every call (with --gallery: its index, whose tile images "
                                    "--register matches).")
@click.option("--gallery", "gallery_dir", type=click.Path(path_type=Path), default=None,
              help="A gallery from g2cl gallery build: the map is not embedded again.")
@click.option("--out", "out_file", type=click.Path(dir_okay=False, path_type=Path),
              default="localise.csv", show_default=True,
              help="One fix per image; the suffix picks the format: .csv, .geojson, .gpx, .gpkg.")
@click.option("--top-k", type=click.IntRange(1, opts.MAX_LISTED), default=5, show_default=True,
              help="Best-matching locations listed per image.")
@opts.heading_options
@click.option("--headings", "headings_file", type=click.Path(dir_okay=False, path_type=Path),
              default=None, metavar="CSV",
              help="Headings per image: a CSV image,heading_deg[,heading_sigma_deg] (image: a "
                   "path relative to the CSV, or a file name); overrides the images' own.")
@click.option("--near", type=str, callback=options.lonlat, default=None, metavar="LON,LAT",
              help="Prior position (a last fix, an INS estimate); needs --radius.")
@click.option("--radius", "radius_m", type=options.finite(0, MAX_EARTH_DISTANCE_M, min_open=True),
              default=None,
              help="Search only the tiles whose centre lies within this many metres of --near.")
@click.option("--exact", is_flag=True, help="Exact search even when the gallery has a faiss index.")
@click.option("--refine-k", type=click.IntRange(1, opts.MAX_LISTED), default=1, show_default=True,
              help="The estimate is the similarity-weighted mean of this many best tile centres "
                   "(1: the best tile's centre, the better estimate in our evaluations).")
@opts.register_options
@opts.calibration_option
@opts.tiles_options
@opts.run_options
def localise(images: tuple[Path, ...], model: Path | None, index_dir: Path | None,
             gallery_dir: Path | None, out_file: Path, top_k: int,
             headings: float | str | None, heading_sigma: float, flips: bool, turns: int,
             unrotated: bool, headings_file: Path | None, near: tuple[float, float] | None, radius_m: float | None,
             exact: bool, refine_k: int, register: bool, matcher: str, k: int, against: str,
             calibration_file: Path | None, engine: str | None, setting: int | None, gallery_splits: tuple[str, ...],
             image_size: int | None, batch_size: int, device: str, overwrite: bool,
             quiet: bool) -> None:
    """Localise each IMAGE (a file, or a folder of images) against --gallery or --index.

    For every image: the estimated lon/lat (the best tile's centre), the --top-k best
    locations with their scores and a confidence (the softmax probability of the best location
    at the training temperature, see g2cl.position.localise). Photos with EXIF GPS also get the
    GPS position and the error of the estimate; one outside the map's extent gets a warning.
    GPS is never needed to localise: photos without it are localised alike (their EXIF time,
    DJI XMP heading and height, and lens), only their error is unknown.
    A model trained north-up turns each image by its heading: its DJI XMP yaw, or --heading.
    With --register (and --index), each image is also registered against its top --register-k
    tiles. The fix (fix_lon, fix_lat) and its stage: the registered position where one
    registered (stage registered), else the retrieval estimate where --calibration calls it
    confident (stage retrieval), else no fix (stage none; lon, lat keep the retrieval's guess).
    """
    from geotiles.outputs import check_destination

    from ..position.inputs import image_files

    _check_choices(index_dir, gallery_dir, model, near, radius_m, register, setting,
                   gallery_splits)
    if headings is not None and headings_file is not None:
        raise click.UsageError("give --heading or --headings, not both")
    paths = image_files(images)  # the cheap checks first: no model is loaded for a typo
    given, sigmas = _given_headings(headings, headings_file, heading_sigma, paths)
    registration = opts.register_config(register, matcher, k, against)
    calibration = opts.read_calibration_option(calibration_file)
    check_destination(out_file, [p for p in (*images, index_dir, gallery_dir, model,
                                             calibration_file) if p],
                      overwrite=overwrite, folder=False)
    from ..deploy.fixes import check_fix_suffix, write_fixes
    from ..position.localise import localise as run_localise

    check_fix_suffix(out_file)
    engine, search_map = open_map(model, index_dir, gallery_dir, engine, device, setting,
                                  gallery_splits, image_size, batch_size, quiet,
                                  register=opts.reads_tiles(registration),
                                  check=opts.calibration_check(calibration, calibration_file))
    calibration = calibration or opts.gallery_calibration(search_map)
    table, warnings = run_localise(
        engine, search_map, paths, headings=given, heading_sigmas=sigmas,
        prior=opts.prior_settings(headings, heading_sigma, flips, turns),
        unrotated=unrotated, near=near, radius_m=radius_m, use_faiss=not exact, top_k=top_k,
        refine_k=refine_k, batch_size=batch_size, progress=options.show_progress(quiet),
        register=registration, calibration=calibration)
    write_fixes(table, out_file)
    for line in warnings:  # after the output: a failed run says one thing, its error
        click.echo(f"Warning: {line}", err=True)
    if not quiet:
        _report(table, top_k)
        click.echo(f"-> {out_file}")


def _given_headings(heading, headings_file, sigma, paths):
    """(headings, sigmas) per image from --heading or --headings (NaN where not given)."""
    import numpy as np

    if headings_file is not None:
        from ..position.photos import headings_csv

        if not headings_file.is_file():
            raise InputError(headings_file, "no such headings CSV")
        given, sigmas = headings_csv(headings_file, paths)
        return given, np.where(np.isfinite(sigmas), sigmas, sigma)
    count = len(paths)
    value = np.nan if heading is None or heading == opts.UNKNOWN_HEADING else float(heading)
    return np.full(count, value), np.full(count, sigma)


def _check_choices(index_dir, gallery_dir, model, near, radius_m, register, setting,
                   gallery_splits) -> None:
    if index_dir is None and gallery_dir is None:
        raise click.UsageError("give --index, --gallery or both")
    if (near is None) != (radius_m is None):
        raise click.UsageError("--near and --radius go together")
    if gallery_dir is not None and (setting is not None or gallery_splits):
        raise click.UsageError("a gallery's tiles were chosen when it was built: --setting and "
                               "--gallery-split go with --index alone")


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
                     f"; not registered ({row['registered_failure']})")
        line += {"registered": "", "retrieval": "; a confident retrieval: the fix",
                 "none": "; no fix (stage none)"}[row["stage"]]
        if row["stage"] == "registered" and pd.notna(row["fix_error_m"]):
            line += f", {row['fix_error_m']:.1f} m from its GPS position"
        click.echo(line)
