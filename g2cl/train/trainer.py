"""The G2CL trainer, readable top to bottom: data, model, optimiser, the epoch loop, checkpoints.

In parts: :func:`_prepare` (data, the decoded-image cache, model, optimiser, schedule),
:func:`_start` (resume or epoch 0), then per epoch :func:`g2cl.train.steps._run_epoch` over its
steps (one batch: pairs, augmentation, forward, loss, backward) and :func:`_end_epoch`
(validation, checkpoints, metrics.csv). Pairs and batches are drawn in :mod:`g2cl.train.sampler`,
the images come from :mod:`g2cl.train.cache` and :mod:`g2cl.train.augment`, the state of a run
is :mod:`g2cl.train.state`.

One process, or several under ``torchrun`` (detected from RANK / WORLD_SIZE / LOCAL_RANK): every
rank draws the same global batch of clustered locations, embeds its own contiguous share of the
locations, and all features are gathered, with their gradients, before the loss, so the
contrastive and geographic losses see the whole global batch exactly as one process would. Each
rank computes the same loss on the same gathered features; the gather's backward sums the
ranks' gradients (world_size times the gradient of one loss) and DDP's average divides that by
world_size again, so the update is that of the single-process loss. Only rank 0 validates and
writes.

An epoch is one pass over the training *locations* (each in one batch, with V pairs), not over
all tile x view pairs: a location has up to scales x epochs x altitudes pairs (18 in DenseUAV)
of the same ground, and a batch may hold a location only once, so a pass over pairs would be
18 near-repeats of this pass; the pairs of a location are redrawn every epoch instead.
"""

from __future__ import annotations

import os
from contextlib import ExitStack, contextmanager
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from geotiles.errors import InputError
from geotiles.index import read_index
from geotiles.neighbours import neighbour_tensors
from geotiles.outputs import OutputExists, check_destination, owned_folder

from ..model.backbones import autocast_dtype
from .cache import build_image_cache
from .checkpoints import (
    capture_rng_state,
    encoder_from_config,
    load_checkpoint,
    restore_training,
    save_checkpoint,
)
from .config import (
    CONFIG_FILE,
    RESUMABLE_OVERRIDES,
    TrainConfig,
    check_world_size,
    config_from_dict,
    read_config,
    save_config,
    uses_neighbours,
)
from .freezing import freeze_stages
from .ground import GroundViews, ground_views
from .history import metric_columns, read_metrics, write_metrics
from .pairs import pair_tables
from .processes import Ranks, seed_everything, start_processes
from .schedule import warmup_cosine
from .stages import Log, stage
from .state import BEST, LAST, METRICS_FILE, Progress, Trainer, TrainResult
from .steps import _run_epoch
from .validation import validation_metrics


def resume_config(out: str | os.PathLike, overrides: dict | None = None) -> TrainConfig:
    """The saved config of RUN with the overrides that do not change what it computes."""
    path = Path(out) / CONFIG_FILE
    config = read_config(path)
    given = {k: v for k, v in (overrides or {}).items() if v is not None}
    changed = {k: v for k, v in given.items() if k not in RESUMABLE_OVERRIDES}
    updated = config_from_dict(changed, config, source="command line")
    differing = [k for k in changed if getattr(updated, k) != getattr(config, k)]
    if differing:
        raise InputError(path, f"a resumed run keeps its settings; cannot change "
                               f"{', '.join(differing)} (allowed: {', '.join(RESUMABLE_OVERRIDES)})")
    return config_from_dict({k: v for k, v in given.items() if k in RESUMABLE_OVERRIDES},
                            config, source="command line")


def train(config: TrainConfig, out: str | os.PathLike, *, resume: bool = False,
          overwrite: bool = False, stop_after: int | None = None,
          progress: bool = False, log: Log | None = None) -> TrainResult:
    """Train (or with ``resume``, continue RUN's last.pt) up to ``config.epochs`` epochs.

    ``stop_after`` ends this invocation after that epoch while keeping the schedule of
    ``config.epochs`` (a time-boxed job; ``resume`` later continues on the same curve).
    ``progress``: progress bars (a terminal); ``log``: called with one line as each stage
    starts and as each epoch ends (:mod:`g2cl.train.stages`), on rank 0; None: quiet.
    Raises InputError for unusable data or settings (memory that runs out in a stage too) and
    NonFiniteLoss if the loss diverges.
    """
    out = Path(out)
    ranks = start_processes(config.device)
    inputs = [config.index] if config.index else []
    try:
        with ExitStack() as claimed:
            def claim() -> None:
                """Rank 0 takes the run folder (lock, manifest) once the data checks passed;
                a first run that fails before its first checkpoint leaves no folder."""
                if ranks.is_main:
                    with _naming_resume(out):
                        claimed.enter_context(owned_folder(
                            out, "g2cl train", inputs, overwrite=overwrite, keep=resume,
                            worth_keeping=lambda folder: (folder / LAST).is_file()))

            if ranks.is_main and not resume:  # the cheap refusal, before reading any data
                with _naming_resume(out):
                    check_destination(out, inputs, overwrite=overwrite, command="g2cl train",
                                      in_place=True)
            return _train(config, out, ranks, resume=resume, stop_after=stop_after,
                          progress=progress and ranks.is_main, claim=claim,
                          log=log if ranks.is_main else None)
    finally:
        if ranks.world_size > 1 and dist.is_initialized():
            dist.destroy_process_group()


@contextmanager
def _naming_resume(out: Path):
    """An existing run folder: say how to continue it, not only how to replace it."""
    try:
        yield
    except OutputExists:
        raise OutputExists(out, "already holds a run; continue it with {resume}",
                           arguments={"resume": "resume=True"}) from None


def _train(config, out: Path, ranks: Ranks, *, resume, stop_after, progress, claim, log):
    check_world_size(config, ranks.world_size)
    if not config.index:
        raise InputError(None, "no index given ({index})", arguments={"index": "index="})
    checkpoint = None
    if resume:
        with stage(f"reading the checkpoint {out / LAST}", log):
            checkpoint = load_checkpoint(out / LAST)
    trainer = _prepare(config, out, ranks, resume=resume, progress=progress, claim=claim,
                       log=log)
    state = _start(trainer, checkpoint, progress, log)
    last_epoch = min(config.epochs, stop_after) if stop_after is not None else config.epochs
    for epoch in range(state.epoch + 1, last_epoch + 1):
        steps = len(trainer.tables.train_rows) // trainer.locations_per_batch
        with stage(f"epoch {epoch} of {config.epochs}: {steps} steps of {config.batch_size} "
                   "pairs", log, sized=True):
            row = _run_epoch(trainer, epoch, progress)
        _end_epoch(trainer, state, row, final=epoch == last_epoch, progress=progress, log=log)
    return TrainResult(out=out, encoder=trainer.encoder, history=state.history,
                       best_epoch=state.best_epoch)


def _prepare(config: TrainConfig, out: Path, ranks: Ranks, *, resume, progress, claim,
             log) -> Trainer:
    """The data (pairs, neighbours, the decoded-image cache), the model, the optimiser, the
    schedule and mixed precision; the run folder is claimed once the data checks passed."""
    device = ranks.device
    seed_everything(config.seed)
    with stage(f"reading the index {config.index}", log):
        index = read_index(config.index)
        tables = pair_tables(index, config)
        neighbour_index, neighbour_distance_m = neighbour_tensors(index)
    locations_per_batch = config.batch_size // config.pairs_per_location
    steps_per_epoch = len(tables.train_rows) // locations_per_batch
    if steps_per_epoch == 0:
        raise InputError(index.root, f"a batch of {config.batch_size} pairs needs "
                         f"{locations_per_batch} training locations, the index has "
                         f"{len(tables.train_rows)}; lower {{batch_size}}",
                         arguments={"batch_size": "batch_size"})
    weights = "random" if resume else config.weights  # a resumed run's are in its checkpoint
    with stage(f"building the encoder ({config.backbone}, weights {weights})", log):
        encoder = encoder_from_config(config, weights="random" if resume else None).to(device)
    try:
        freeze_stages(encoder.backbone, config.frozen_stages)
    except ValueError as exc:
        raise InputError(None, f"{{frozen_stages}} {config.frozen_stages}: {exc}",
                         arguments={"frozen_stages": "frozen_stages"}) from None
    claim()
    cache, ground = _image_cache(config, tables, config.image_size or encoder.input_size, out,
                                 ranks, resume=resume, progress=progress, log=log)
    loss_neighbours = None
    if uses_neighbours(config):
        loss_neighbours = (torch.from_numpy(neighbour_index).to(device),
                           torch.from_numpy(neighbour_distance_m).float().to(device))
    local_locations = locations_per_batch // ranks.world_size
    local_pairs = slice(ranks.rank * local_locations * config.pairs_per_location,
                        (ranks.rank + 1) * local_locations * config.pairs_per_location)

    optimizer = torch.optim.AdamW(encoder.parameters(), lr=config.lr,
                                  weight_decay=config.weight_decay)
    warmup_steps = round(config.warmup_epochs * steps_per_epoch)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, warmup_cosine(config.epochs * steps_per_epoch, warmup_steps))
    amp_dtype = autocast_dtype(device, config.backbone) if config.amp else None
    scaler = torch.amp.GradScaler(device.type) if amp_dtype == torch.float16 else None
    model = encoder
    if ranks.world_size > 1:
        model = torch.nn.parallel.DistributedDataParallel(
            encoder, device_ids=[device.index] if device.type == "cuda" else None)
    validating = tables.has_validation and config.val_every > 0
    return Trainer(config, out, ranks, tables, cache, neighbour_index, loss_neighbours, encoder,
                   model, optimizer, scheduler, scaler, amp_dtype, locations_per_batch,
                   local_pairs, validating, metric_columns(config, validating), ground)


def _image_cache(config: TrainConfig, tables, image_size: int, out: Path, ranks: Ranks, *,
                 resume: bool, progress: bool, log) -> tuple[np.ndarray, GroundViews | None]:
    """Rank 0 writes the run's config and decodes the images into the cache (unless a cache of
    them is there), then the other ranks read it; with the heading-doubt turn made from the
    ground, its views' ground squares too (g2cl.train.ground)."""
    wants_ground = config.heading_doubt_deg > 0 and config.heading_doubt_ground
    ground = None
    cache_dir = Path(config.cache_dir) if config.cache_dir else out / "cache"
    if ranks.is_main:
        if not resume:
            for stale in (LAST, BEST, METRICS_FILE):
                (out / stale).unlink(missing_ok=True)
        save_config(config, out / CONFIG_FILE)
        with stage(f"the decoded-image cache: {len(tables.images):,} images at {image_size} px "
                   f"in {cache_dir}", log):
            cache = build_image_cache(tables.images, image_size, cache_dir,
                                      headings=tables.headings, workers=config.workers,
                                      progress=progress)
        if wants_ground:
            with stage("the heading-doubt views' ground squares", log):
                ground = ground_views(tables, image_size, cache_dir, workers=config.workers,
                                      progress=progress)
    ranks.barrier()
    if not ranks.is_main:
        cache = build_image_cache(tables.images, image_size, cache_dir, headings=tables.headings,
                                  workers=config.workers)
        if wants_ground:
            ground = ground_views(tables, image_size, cache_dir, workers=config.workers)
    return cache, ground


def _start(trainer: Trainer, checkpoint: dict | None, progress: bool, log) -> Progress:
    """A resumed run's state from its checkpoint; a new run's epoch 0 (the untrained encoder,
    the baseline training must beat) when it validates."""
    state = Progress()
    ranks = trainer.ranks
    metrics_path = trainer.out / METRICS_FILE
    if checkpoint is not None:
        restore_training(checkpoint, trainer.encoder, trainer.optimizer, trainer.scheduler,
                         trainer.scaler)
        state.epoch = checkpoint["epoch"]
        state.best_score = checkpoint["metrics"].get("best_score")
        state.best_epoch = checkpoint["metrics"].get("best_epoch")
        state.history = read_metrics(metrics_path, state.epoch) if ranks.is_main else []
    elif ranks.is_main and trainer.validating:
        with stage("validating the untrained encoder (epoch 0)", log):
            state.history.append({"epoch": 0, **validation_metrics(
                trainer.encoder, trainer.tables, trainer.cache, ranks.device, progress)})
    if ranks.is_main:
        write_metrics(metrics_path, trainer.columns, state.history)
    ranks.barrier()
    return state


def _end_epoch(trainer: Trainer, state: Progress, row: dict, *, final: bool, progress: bool,
               log=None) -> None:
    """Rank 0 validates when due, keeps the best score, and writes last.pt (best.pt when the
    validation score improved) and metrics.csv.

    Only 'val' views score a checkpoint. Without them there is no best.pt at all: a fallback on
    the training loss would name a file "best" that no held-out view chose, and the test views
    are never read (g2cl.train.pairs.pair_tables)."""
    config, ranks, epoch = trainer.config, trainer.ranks, row["epoch"]
    validating = trainer.validating and (epoch % config.val_every == 0 or final)
    if ranks.is_main:
        if validating:
            with stage(f"validating epoch {epoch}", log):
                row.update(validation_metrics(trainer.encoder, trainer.tables, trainer.cache,
                                              ranks.device, progress))
        score = (row["val_recall_1"], row["val_sdm_1"]) if validating else None
        improved = score is not None and (state.best_score is None
                                          or tuple(score) > tuple(state.best_score))
        if improved:
            state.best_score, state.best_epoch = list(score), epoch
        saved = dict(model=trainer.model, optimizer=trainer.optimizer, scheduler=trainer.scheduler,
                     epoch=epoch, config=config, rng_state=capture_rng_state(),
                     scaler=trainer.scaler,
                     metrics={**row, "best_score": state.best_score, "best_epoch": state.best_epoch})
        save_checkpoint(trainer.out / LAST, **saved)
        if improved:
            save_checkpoint(trainer.out / BEST, **saved)
        state.history.append(row)
        write_metrics(trainer.out / METRICS_FILE, trainer.columns, state.history)
        if log is not None:
            log(_summary(row))
    state.epoch = epoch
    ranks.barrier()


def _summary(row: dict) -> str:
    parts = [f"epoch {row['epoch']}"]
    parts += [f"{key.removeprefix('loss_')} {value:.4f}" for key, value in row.items()
              if key.startswith("loss_") or key.endswith("_share") or key.startswith("val_")]
    parts.append(f"{row['pairs_per_s']:.1f} pairs/s")
    return ", ".join(parts)
