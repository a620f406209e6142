"""A new region with no training there: the map cut, embedded by the base model, and the photos
localised and tracked against it.

    python pipelines/localise_region.py RASTER [RASTER ...] --out RUN [--photos DIR] [--track]
        [--register] [--checkpoint MODEL] [--size 62] [--spacing 20] [--scales 2] [--tile-px 160]

A thin command line over g2cl.pipeline.new_region.run_new_region. RASTER(s) are the user's
satellite map (any CRS); no orthophoto and no training are needed: the encoder is the shipped
base model (g2cl/model/base/MODEL_CARD.md), or --checkpoint. Results: RUN/data, RUN/gallery,
RUN/fixes.gpkg and .csv, RUN/track (with --track) and RUN/report.md. Each step records itself
in RUN/pipeline.json: a rerun with the same settings skips what is done, other settings are
refused without --overwrite.
"""

from __future__ import annotations

import sys

from g2cl.pipeline import NewRegionJob, run, run_new_region
from g2cl.pipeline.cli import OneLineParser, exit_cleanly, finite_float
from g2cl.pipeline.new_region import TILE_SETTINGS
from g2cl.pipeline.presets import Preset


def make_parser() -> OneLineParser:
    """The script's options (the README's doc check reads them too)."""
    parser = OneLineParser(description=__doc__.splitlines()[0])
    parser.add_argument("rasters", nargs="+", help="the satellite map: one raster, or epochs of it")
    parser.add_argument("--out", required=True, help="run directory")
    parser.add_argument("--photos", help="a folder of drone photos to localise (their EXIF GPS, where "
                        "present, is only the truth of the errors)")
    parser.add_argument("--track", action="store_true", help="also track the photos as one flight")
    parser.add_argument("--register", action="store_true",
                        help="register the photos against their top-5 tiles (fixes in metres)")
    parser.add_argument("--checkpoint", help="the model [default: the shipped base model]")
    parser.add_argument("--nodata", type=finite_float, help="value of empty areas in files without a nodata tag")
    parser.add_settings(Preset, TILE_SETTINGS)
    parser.add_run_options()
    return parser


def main(argv=None) -> int:
    parser = make_parser()
    args = parser.parse_args(argv)
    run.QUIET = args.quiet
    tiles = {name: getattr(args, name) for name in TILE_SETTINGS if getattr(args, name) is not None}
    with parser.worded():
        if args.track and not args.photos:
            parser.error("--track needs --photos")
        run_new_region(NewRegionJob(rasters=tuple(args.rasters), out=args.out, photos=args.photos,
                                    model=args.checkpoint, nodata=args.nodata, tiles=tiles,
                                    register=args.register, track=args.track, device=args.device,
                                    overwrite=args.overwrite,
                                    progress=not args.quiet and sys.stderr.isatty()))
    return 0


if __name__ == "__main__":
    exit_cleanly(main)
