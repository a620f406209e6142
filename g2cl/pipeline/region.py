"""The whole chain for one region: cut, simulate UAV views, neighbours, split, train, evaluate,
and the optional steps after training (registration, real photos, flights).

The satellite rasters are the epochs of the region; UAV views are rendered from the orthophoto
(default: the first raster), so a finer or differently processed orthophoto gives a real
cross-platform gap. Results: RUN/data (tiles, views, index.gpkg), RUN/train (checkpoints,
metrics.csv), RUN/eval (metrics.json, rankings.csv, results.gpkg, plots) and RUN/report.md.

The optional steps are additive: each leaves RUN/eval as it is. ``register``: the test views
registered against their tiles (RUN/eval-registered); ``photos``: real photos localised
(RUN/photos.csv), their camera shaping the simulated one; ``flights``: N lawnmower surveys
flown over the test split after training and tracked (RUN/eval-flights).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import pandas as pd

from geotiles.flight import fly

from ..model.devices import resolve_device
from ..train.config import TrainConfig
from .fitting import (
    add_sizing_report,
    fit_budget_to_map,
    fit_preset_to_region,
    fit_training_to_split,
)
from .presets import (
    LEG_SPACINGS,
    OVERRIDABLE,
    PRESETS,
    Preset,
    cut_options,
    flight_config,
    photo_camera,
    simulate_config,
)
from .report import add_flights_report, add_registration_report, write_report
from .run import Run, log
from .steps import evaluate_step, photos_step, prepare_data, train_step


@dataclass(frozen=True)
class RegionJob:
    """One region run: its inputs, its preset (with overrides) and its optional steps."""

    rasters: tuple[str, ...]
    out: str
    ortho: str | None = None  # the orthophoto the UAV views are rendered from; None: rasters[0]
    nodata: float | None = None
    preset: str = "default"  # a key of PRESETS
    overrides: dict = field(default_factory=dict)  # Preset fields (OVERRIDABLE)
    photos: str | None = None
    register: bool = False
    flights: int = 0
    device: str = "auto"
    overwrite: bool = False
    progress: bool = False
    # Fine-tune the shipped base model (g2cl.model.base) for a third of the epochs, instead of
    # training from ImageNet weights.
    from_base: bool = False

    @property
    def view_source(self) -> str:
        return self.ortho or self.rasters[0]


def job_preset(job: RegionJob) -> tuple[Preset, str]:
    """The preset a job runs with: the named one, the photos' camera, then the overrides, the
    geometry fitted to the orthophoto's size and the budget to the map's resolution; and the
    sentence saying how the budget was chosen."""
    preset = PRESETS[job.preset]
    if job.photos:  # the photos' camera unless the overrides say otherwise
        camera = photo_camera(job.photos, preset.view_size[0])
        preset = replace(preset, **camera)
        log("simulated camera from the photos' EXIF: " + ", ".join(
            f"{name} {value:.1f}" if name == "hfov_deg" else f"{name} {value[0]}x{value[1]}"
            for name, value in camera.items()))
    unknown = set(job.overrides) - set(OVERRIDABLE)
    if unknown:
        raise ValueError(f"not a preset setting a run may change: {', '.join(sorted(unknown))}")
    preset = replace(preset, **{k: v for k, v in job.overrides.items() if v is not None})
    preset = fit_preset_to_region(preset, job.view_source, job.nodata, job.overrides)
    preset, budget = fit_budget_to_map(preset, job.rasters, job.view_source, job.nodata,
                                       job.overrides)
    cut_options(preset, job.nodata)  # refuses a cut that cannot work, before any folder is made
    simulate_config(preset)
    return preset, budget


def _settings(job: RegionJob, preset: Preset, budget: str, device: str) -> dict:
    return {
        "budget": budget,
        "rasters": [str(Path(r).resolve()) for r in job.rasters],
        "ortho": str(Path(job.view_source).resolve()),
        "nodata": job.nodata,
        "preset": asdict(preset),
        "device": job.device,
        "from_base": job.from_base,
    }


def training_config(preset: Preset, data: Path, epochs: int, batch_size: int, device: str,
                    cache: Path) -> TrainConfig:
    """What the region's training runs with: the fitted preset's budget and randomisation."""
    return TrainConfig(index=str(data), epochs=epochs, batch_size=batch_size,
                       image_size=preset.image_size, lr=preset.lr, seed=preset.seed,
                       appearance_strength=preset.appearance_strength,
                       appearance_probability=preset.appearance_probability,
                       batch_norm=preset.batch_norm, appearance_mix=preset.appearance_mix,
                       device=device, cache_dir=str(cache))


# The base model's stem and first stages kept when fine-tuning from it: chosen on naip-xt's
# buffer views (benchmarks/zeroshot.py's fine-tuning, 4 epochs: Recall@1 67.5 with none frozen,
# 68.3 with 2, 67.4 with 3, 62.1 with 4), in two thirds of the time of none.
FROM_BASE_FROZEN_STAGES = 2


def from_base(config: TrainConfig) -> TrainConfig:
    """A training config made to fine-tune the shipped base model: its weights and batch-norm
    mode (the network it starts from), a third of the epochs (rounded up), half an epoch of
    warm-up, its stem and first :data:`FROM_BASE_FROZEN_STAGES` stages kept."""
    from ..model.base import base_model
    from ..model.checkpoint import load_model

    _, card = load_model(base_model())
    return replace(config, weights="base", batch_norm=card.batch_norm, photometric=card.photometric,
                   backbone=card.backbone, epochs=max(1, -(-config.epochs // 3)),
                   warmup_epochs=min(config.warmup_epochs, 0.5),
                   frozen_stages=FROM_BASE_FROZEN_STAGES)


def run_region(job: RegionJob) -> Path:
    """Run (or pick up) the chain for ``job``; returns RUN/report.md."""
    preset, budget = job_preset(job)
    device = resolve_device(job.device)
    inputs = [*job.rasters, *([job.ortho] if job.ortho else []), *([job.photos] if job.photos else [])]
    with Run(Path(job.out), _settings(job, preset, budget, device), job.overwrite, inputs,
             "pipelines/train_region.py") as run:
        return _run_steps(run, job, preset, device)


def _run_steps(run: Run, job: RegionJob, preset: Preset, device: str) -> Path:
    out = run.out
    started = time.perf_counter()

    def seconds() -> float:
        return round(time.perf_counter() - started, 1)

    data = prepare_data(run, preset, job.rasters, job.view_source, job.nodata, job.progress)
    if not run.done("train"):
        log("training")
        batch_size, epochs, fitted = fit_training_to_split(data, preset, job.overrides)
        config = training_config(preset, data, epochs, batch_size, device, run.out / "cache")
        if job.from_base:
            config = from_base(config)
            epochs, fitted = config.epochs, f"{fitted}; from the base model, a third of the epochs"
        train_step(run, config, job.progress)
        run.finish("train", batch_size=batch_size, epochs=epochs, fitted=fitted, seconds=seconds())
    if not run.done("evaluate"):
        log("evaluating")
        metrics = evaluate_step(run, data, device, job.progress)
        run.finish("evaluate", seconds=seconds())
    else:
        metrics = json.loads((out / "eval" / "metrics.json").read_text())
    registered = _registered(run, job, data, device, seconds) if job.register else None
    photos = _photos(run, job, data, device, seconds) if job.photos else None
    flights = _flights(run, job, preset, data, device, seconds) if job.flights else None
    write_report(out, run, metrics, "Region run", photos)
    add_sizing_report(out / "report.md", run)
    if registered is not None or (photos is not None and "fix_error_m" in photos):
        add_registration_report(out / "report.md", registered, photos)
    if flights is not None:
        add_flights_report(out / "report.md", flights)
    log(f"done in {time.perf_counter() - started:.0f} s: {out / 'report.md'}")
    return out / "report.md"


def _registered(run: Run, job: RegionJob, data: Path, device: str, seconds) -> dict:
    """The test views registered against their retrieved tiles (RUN/eval-registered): additive,
    like the photos, registration never changes the retrieval, and RUN/eval is left as it is
    (the images are embedded again)."""
    if not run.done("register"):
        from ..position.settings import RegisterConfig

        log("registering the test views against their retrieved tiles")
        evaluate_step(run, data, device, job.progress, into="eval-registered",
                      register=RegisterConfig())
        run.finish("register", seconds=seconds())
    return json.loads((run.out / "eval-registered" / "metrics.json").read_text())


def _photos(run: Run, job: RegionJob, data: Path, device: str, seconds) -> pd.DataFrame:
    """The real photos localised (RUN/photos.csv). Photos never take part in training; only
    their camera (job_preset) shapes it, so they may come later when the overrides give the
    run's camera."""
    facts = {"dir": str(Path(job.photos).resolve()), "register": bool(job.register)}
    if not _done_with(run, "photos", facts):
        log("localising the real photos")
        photos_step(run, data, job.photos, device, job.register)
        run.finish("photos", **facts, seconds=seconds())
    return pd.read_csv(run.out / "photos.csv")


def _flights(run: Run, job: RegionJob, preset: Preset, data: Path, device: str,
             seconds) -> dict:
    """Lawnmower surveys flown over the test split after training (never trained on) and
    tracked (RUN/eval-flights); returns their ``flights`` block."""
    config = flight_config(preset, job.flights, LEG_SPACINGS[job.preset])
    facts = json.loads(json.dumps({"ortho": str(Path(job.view_source).resolve()),
                                   "flight": asdict(config)}))
    if not _done_with(run, "fly", facts):
        log(f"flying {config.flights} survey(s) over the test split")
        # Replaces the flights of an earlier run's --flights, which share the pattern and seed.
        fly(job.view_source, data, config, nodata=job.nodata, overwrite=True)
        run.finish("fly", **facts, seconds=seconds())
    if not _done_with(run, "track-flights", facts):
        log("tracking the flights")
        evaluate_step(run, data, device, job.progress, into="eval-flights")
        run.finish("track-flights", **facts, seconds=seconds())
    return json.loads((run.out / "eval-flights" / "metrics.json").read_text())["flights"]


def _done_with(run: Run, step: str, facts: dict) -> bool:
    """Whether ``step`` finished with these ``facts`` (an optional step reruns when they change)."""
    return {k: run.state["done"].get(step, {}).get(k) for k in facts} == facts
