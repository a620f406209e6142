"""The chain for a DenseUAV tree: import, neighbours, train, evaluate as DenseUAV defines it.

The tree is laid out as DenseUAV ships it (see :mod:`geotiles.denseuav`); no image is copied.
The satellite images of each location follow the paper's Table 1 setting; queries are the drone
images of the test locations, the gallery the satellite images of all locations. Results:
RUN/data/index.gpkg, RUN/train, RUN/eval (metrics.json, rankings.csv, results.gpkg, plots) and
RUN/report.md.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

from geotiles.denseuav import import_denseuav
from geotiles.neighbours import compute_neighbours

from ..model.devices import resolve_device
from ..train.config import TrainConfig
from .report import write_report
from .run import Run, log
from .steps import evaluate_step, train_step

TRAIN_SETTINGS = ("epochs", "batch_size", "image_size", "backbone", "weights", "device", "seed")


@dataclass(frozen=True)
class DenseUAVJob:
    root: str
    setting: int  # 1..6, the paper's Table 1
    out: str
    train: TrainConfig  # its index and cache_dir are the run's own
    k: int = 8  # neighbours per location for the geographic loss
    overwrite: bool = False
    progress: bool = False


def run_denseuav(job: DenseUAVJob) -> Path:
    """Run (or pick up) the chain for ``job``; returns RUN/report.md."""
    config = replace(job.train, setting=job.setting)
    settings = {"root": str(Path(job.root).resolve()), "setting": job.setting, "k": job.k,
                "train": {k: getattr(config, k) for k in TRAIN_SETTINGS}}
    with Run(Path(job.out), settings, job.overwrite, [job.root], "pipelines/train_denseuav.py") as run:
        return _run_steps(run, job, config)


def _run_steps(run: Run, job: DenseUAVJob, config: TrainConfig) -> Path:
    out, progress = run.out, job.progress
    data = out / "data"
    device = resolve_device(config.device)
    started = time.perf_counter()
    if not run.done("import"):
        log("importing the DenseUAV tree")
        imported = import_denseuav(job.root, data, setting=job.setting, overwrite=True)
        run.finish("import", locations=len(imported.locations), images=len(imported.tiles))
    if not run.done("neighbours"):
        compute_neighbours(data, job.k)
        run.finish("neighbours", k=job.k)
    if not run.done("train"):
        log("training")
        train_step(run, replace(config, index=str(data), cache_dir=str(out / "cache")), progress)
        run.finish("train", seconds=round(time.perf_counter() - started, 1))
    log("evaluating")
    metrics = evaluate_step(run, data, device, progress)
    run.finish("evaluate", seconds=round(time.perf_counter() - started, 1))
    write_report(out, run, metrics, f"DenseUAV, setting {job.setting}")
    log(f"done in {time.perf_counter() - started:.0f} s: {out / 'report.md'}")
    return out / "report.md"
