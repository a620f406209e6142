"""The steps of a pipeline run, each a call into the library with the run's folders.

Every step writes into its own part of RUN (``data``, ``train``, ``eval``, ...) and records its
completion in RUN/pipeline.json (:class:`g2cl.pipeline.run.Run`); the caller decides which
steps are due.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterable
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING

from geotiles.cut import cut
from geotiles.index import read_index
from geotiles.neighbours import compute_neighbours
from geotiles.outputs import atomic_file
from geotiles.simulate import simulate
from geotiles.split import split_dataset

from .presets import Preset, cut_options, simulate_config
from .run import Run, log

if TYPE_CHECKING:
    from ..position.settings import RegisterConfig
    from ..train.config import TrainConfig


def prepare_data(run: Run, preset: Preset, rasters: Iterable[str | os.PathLike],
                 ortho: str | os.PathLike, nodata: float | None, progress: bool) -> Path:
    """Cut, simulate, neighbours and split into RUN/data, skipping the steps already done."""
    data = run.out / "data"
    started = time.perf_counter()
    if not run.done("cut"):
        log("cutting satellite tiles")
        cut(rasters, data, cut_options(preset, nodata), overwrite=True, progress=progress)
        run.finish("cut", seconds=round(time.perf_counter() - started, 1))

    if not run.done("simulate"):
        log("simulating UAV views")
        report = simulate(ortho, data, simulate_config(preset), nodata=nodata,
                          overwrite=True, progress=progress)
        run.finish("simulate", views=report.views_written, skipped=report.views_skipped,
                   seconds=round(time.perf_counter() - started, 1))

    if not run.done("neighbours"):
        compute_neighbours(data, preset.neighbours_k)
        run.finish("neighbours", k=preset.neighbours_k)

    if not run.done("split"):
        log("splitting by spatial blocks")
        report = split_dataset(data, test_fraction=preset.test_fraction, buffer_m=preset.buffer_m,
                               seed=preset.seed, block_m=None, overwrite=True)
        run.finish("split", report=_jsonable(report))

    return data


def _jsonable(report) -> dict:
    raw = asdict(report) if hasattr(report, "__dataclass_fields__") else dict(vars(report))
    return json.loads(json.dumps(raw, default=str))


def train_step(run: Run, config: TrainConfig, progress: bool) -> None:
    """Train into RUN/train, resuming an interrupted training of this run."""
    from ..train.trainer import train

    resume = (run.out / "train" / "last.pt").is_file()
    train(config, run.out / "train", resume=resume, overwrite=not resume, progress=progress,
          log=log)


def _engine(run: Run, device: str):
    """RUN/train's last checkpoint (never one picked on the test views) as a torch engine."""
    from ..deploy.engines import load_engine

    return load_engine(run.out / "train", device=device)


def evaluate_step(run: Run, data: Path, device: str, progress: bool, *, into: str = "eval",
                  register: RegisterConfig | None = None) -> dict:
    """Evaluate RUN/train's last checkpoint on the index in ``data`` into RUN/``into``.

    ``register`` (a :class:`g2cl.position.register.RegisterConfig`) also registers the test
    views against their retrieved tiles. The index's flights, if any, are tracked too
    (:mod:`g2cl.evaluation.evaluate`).
    """
    from ..evaluation.evaluate import evaluate

    return evaluate(_engine(run, device), read_index(data), run.out / into, overwrite=True,
                    progress=progress, register=register)


def photos_step(run: Run, data: Path, photo_dir: str | os.PathLike, device: str,
                register: bool) -> None:
    """Real drone photos localised against the satellite tiles into RUN/photos.csv (their
    EXIF GPS, where they have one, is the truth of the errors; none is needed)."""
    from geotiles.photos import find_photos

    from ..position.localise import localise
    from ..position.settings import RegisterConfig
    from ..search.calibration import CALIBRATION_FILE, read_calibration
    from ..search.map import SearchMap

    engine = _engine(run, device)
    search_map = SearchMap.from_index(engine, read_index(data))
    calibration = run.out / "eval" / CALIBRATION_FILE  # fitted on views, never on photos
    table, _ = localise(engine, search_map, find_photos(photo_dir),
                        register=RegisterConfig() if register else None,
                        calibration=read_calibration(calibration) if calibration.is_file()
                        else None)
    with atomic_file(run.out / "photos.csv") as temporary:
        table.to_csv(temporary, index=False)
