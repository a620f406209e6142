"""The chain for a DenseUAV tree: import, neighbours, train, evaluate as DenseUAV defines it.

    python pipelines/train_denseuav.py ROOT --setting 1..6 --out RUN [--epochs 50] [--device cuda]

ROOT is laid out as DenseUAV ships it (see geotiles/denseuav.py); no image is copied. The
satellite images of each location follow the paper's Table 1 setting; queries are the drone
images of the test locations, the gallery the satellite images of all locations. Results:
RUN/data/index.gpkg, RUN/train, RUN/eval (metrics.json, rankings.csv, results.gpkg, plots) and
RUN/report.md. Reruns pick up where a run stopped. A thin command line over
g2cl.pipeline.run_denseuav (g2cl/pipeline/denseuav.py).
"""

from __future__ import annotations

import argparse
import sys

from g2cl.pipeline import DenseUAVJob, run, run_denseuav
from g2cl.pipeline.cli import OneLineParser, exit_cleanly
from g2cl.train.config import TrainConfig

# The training settings this script offers (the rest: TrainConfig's defaults).
TRAIN_OPTIONS = ("epochs", "batch_size", "image_size", "backbone", "weights", "seed", "device")
MAX_NEIGHBOURS = 1024  # the geographic loss weighs a location's own neighbourhood, not the map


def neighbour_count(text: str) -> int:
    """An argparse type: a whole number of neighbours from 1 to MAX_NEIGHBOURS."""
    try:
        value = int(text)
    except ValueError:
        value = None
    if value is None or not 1 <= value <= MAX_NEIGHBOURS:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number of neighbours from 1 "
                                         f"to {MAX_NEIGHBOURS}")
    return value


def make_parser() -> OneLineParser:
    """The script's options (the README's doc check reads them too)."""
    parser = OneLineParser(description=__doc__.splitlines()[0])
    parser.add_argument("root", help="DenseUAV root (train/, test/, Dense_GPS_*.txt)")
    parser.add_argument("--setting", type=int, choices=range(1, 7), required=True,
                        help="satellite images per location as in the paper's Table 1")
    parser.add_argument("--out", required=True, help="run directory")
    parser.add_argument("--k", type=neighbour_count, default=8,
                        help=f"neighbours per location for the geographic loss (1 to {MAX_NEIGHBOURS})")
    parser.add_settings(TrainConfig, TRAIN_OPTIONS)
    parser.add_argument("--overwrite", action="store_true")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    return parser


def main(argv=None) -> int:
    parser = make_parser()
    args = parser.parse_args(argv)
    run.QUIET = args.quiet
    with parser.worded():
        config = TrainConfig(setting=args.setting, **{name: getattr(args, name) for name in
                                                      TRAIN_OPTIONS if getattr(args, name) is not None})
        run_denseuav(DenseUAVJob(root=args.root, setting=args.setting, out=args.out, train=config,
                                 k=args.k, overwrite=args.overwrite,
                                 progress=not args.quiet and sys.stderr.isatty()))
    return 0


if __name__ == "__main__":
    exit_cleanly(main)
