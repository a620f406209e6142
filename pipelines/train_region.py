"""The whole chain for one region: cut, simulate UAV views, neighbours, split, train, evaluate.

    python pipelines/train_region.py RASTER [RASTER ...] --out RUN [--ortho ORTHO] [--quick]
        [--register] [--photos DIR] [--flights N] [--from-base]

A thin command line over g2cl.pipeline.run_region (see g2cl/pipeline/region.py for the chain
and g2cl/pipeline/presets.py for the presets). RASTER(s) are the satellite epochs of the
region; UAV views are rendered from ORTHO (default: the first RASTER). Results: RUN/data,
RUN/train, RUN/eval and RUN/report.md; --register, --photos and --flights add steps after
training that leave RUN/eval as it is.

Each step records its completion in RUN/pipeline.json with the settings it ran with. A rerun
with the same settings skips the finished steps and picks up where an interrupted run stopped
(training resumes from its last checkpoint); other settings are refused without --overwrite,
so old and new outputs never mix. --from-base fine-tunes the shipped base model for a third of
the epochs instead of training from ImageNet weights.
"""

from __future__ import annotations

import argparse
import sys

from g2cl.pipeline import RegionJob, run, run_region
from g2cl.pipeline.cli import OneLineParser, exit_cleanly, finite_float
from g2cl.pipeline.presets import MAX_FLIGHTS, OVERRIDABLE, Preset


def flight_count(text: str) -> int:
    """An argparse type: a whole number of flights from 0 to MAX_FLIGHTS."""
    try:
        value = int(text)
    except ValueError:
        value = None
    if value is None or not 0 <= value <= MAX_FLIGHTS:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number of flights from 0 to "
                                         f"{MAX_FLIGHTS}")
    return value


def _size(text: str) -> tuple[int, int]:
    width, height = text.lower().split("x")
    return int(width), int(height)


def make_parser() -> OneLineParser:
    """The script's options (the README's doc check reads them too)."""
    parser = OneLineParser(description=__doc__.splitlines()[0])
    parser.add_argument("rasters", nargs="+", help="satellite raster(s): epochs of one region")
    parser.add_argument("--out", required=True, help="run directory")
    parser.add_argument("--ortho", help="orthophoto the UAV views are rendered from (default: first raster)")
    parser.add_argument("--nodata", type=finite_float, help="value of empty areas in files without a nodata tag")
    parser.add_argument("--quick", action="store_true", help="the small preset (embedded sample, minutes)")
    parser.add_argument("--photos", help="a folder of real drone photos to localise after training (their EXIF "
                        "GPS, where present, is the truth of the errors; none is needed); the "
                        "simulated camera (field of view, aspect) is taken from their EXIF")
    parser.add_settings(Preset, [name for name in OVERRIDABLE if name != "view_size"])
    parser.add_argument("--view-px", "--view-size", dest="view_size", type=_size,
                        help="simulated view size in pixels WxH, e.g. 256x144 (8 to 4096 a side)")
    parser.add_argument("--register", action="store_true",
                        help="also register the test views (and photos) against their top-5 tiles")
    parser.add_argument("--flights", type=flight_count, default=0,
                        help=f"after training, fly this many lawnmower surveys (0 to {MAX_FLIGHTS}) "
                        "over the test split and track them (RUN/eval-flights)")
    parser.add_argument("--from-base", action="store_true",
                        help="fine-tune the shipped base model (a third of the epochs) instead of "
                        "training from ImageNet weights")
    parser.add_run_options()
    return parser


def main(argv=None) -> int:
    parser = make_parser()
    args = parser.parse_args(argv)
    run.QUIET = args.quiet
    overrides = {name: getattr(args, name) for name in OVERRIDABLE if getattr(args, name) is not None}
    with parser.worded():
        run_region(RegionJob(rasters=tuple(args.rasters), out=args.out, ortho=args.ortho,
                             nodata=args.nodata, preset="quick" if args.quick else "default",
                             overrides=overrides, photos=args.photos, register=args.register,
                             flights=args.flights, device=args.device, overwrite=args.overwrite,
                             from_base=args.from_base,
                             progress=not args.quiet and sys.stderr.isatty()))
    return 0


if __name__ == "__main__":
    exit_cleanly(main)
