"""The chain for a DenseUAV tree: import, neighbours, train, evaluate as DenseUAV defines it.

    python pipelines/train_denseuav.py ROOT --setting 1..6 --out RUN [--epochs 50] [--device cuda]

ROOT is laid out as DenseUAV ships it (see geotiles/denseuav.py); no image is copied. The
satellite images of each location follow the paper's Table 1 setting; queries are the drone
images of the test locations, the gallery the satellite images of all locations. Results:
RUN/data/index.gpkg, RUN/train, RUN/eval (metrics.json, rankings.csv, results.gpkg, plots) and
RUN/report.md. Reruns pick up where a run stopped (see runs.py).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from g2cl.backbones import DEFAULT_BACKBONE
from g2cl.config import TrainConfig
from geotiles.denseuav import import_denseuav
from geotiles.neighbours import compute_neighbours
import runs
from runs import OneLineParser, Run, evaluate_step, exit_cleanly, log, train_step, write_report

def run_pipeline(args) -> Path:
    out = Path(args.out)
    config = TrainConfig(epochs=args.epochs, batch_size=args.batch_size, image_size=args.image_size,
                         backbone=args.backbone, weights=args.weights, device=args.device,
                         setting=args.setting, seed=args.seed)
    settings = {"root": str(Path(args.root).resolve()), "setting": args.setting, "k": args.k,
                "train": {k: getattr(config, k) for k in ("epochs", "batch_size", "image_size", "backbone",
                                                          "weights", "device", "seed")}}
    with Run(out, settings, args.overwrite, [args.root], "pipelines/train_denseuav.py") as run:
        return _run_steps(run, args, config)


def _run_steps(run: Run, args, config: TrainConfig) -> Path:
    out = run.out
    progress = not args.quiet and sys.stderr.isatty()
    data = out / "data"
    started = time.perf_counter()
    if not run.done("import"):
        log("importing the DenseUAV tree")
        imported = import_denseuav(args.root, data, setting=args.setting, overwrite=True)
        run.finish("import", locations=len(imported.locations), images=len(imported.tiles))
    if not run.done("neighbours"):
        compute_neighbours(data, args.k)
        run.finish("neighbours", k=args.k)
    if not run.done("train"):
        log("training")
        train_step(run, TrainConfig(**{**vars(config), "index": str(data), "cache_dir": str(out / "cache")}),
                   progress)
        run.finish("train", seconds=round(time.perf_counter() - started, 1))
    log("evaluating")
    metrics = evaluate_step(run, data, args.device, progress)
    run.finish("evaluate", seconds=round(time.perf_counter() - started, 1))
    write_report(out, run, metrics, f"DenseUAV, setting {args.setting}")
    log(f"done in {time.perf_counter() - started:.0f} s: {out / 'report.md'}")
    return out / "report.md"


def main(argv=None) -> int:
    parser = OneLineParser(description=__doc__.splitlines()[0])
    parser.add_argument("root", help="DenseUAV root (train/, test/, Dense_GPS_*.txt)")
    parser.add_argument("--setting", type=int, choices=range(1, 7), required=True,
                        help="satellite images per location as in the paper's Table 1")
    parser.add_argument("--out", required=True, help="run directory")
    parser.add_argument("--k", type=int, default=8, help="neighbours per location for the geographic loss")
    parser.add_argument("--epochs", type=int, default=TrainConfig.epochs)
    parser.add_argument("--batch-size", type=int, default=TrainConfig.batch_size)
    parser.add_argument("--image-size", type=int, default=None, help="default: the backbone's")
    parser.add_argument("--backbone", default=DEFAULT_BACKBONE)
    parser.add_argument("--weights", default="imagenet", help='"imagenet", "random" or a weights file')
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="auto")
    parser.add_argument("--overwrite", action="store_true")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    runs.QUIET = args.quiet
    run_pipeline(args)
    return 0


if __name__ == "__main__":
    exit_cleanly(main)
