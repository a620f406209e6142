"""The G2CL trainer, readable top to bottom: data, model, optimiser, the epoch loop, checkpoints.

In parts: :func:`_prepare` (data, the decoded-image cache, model, optimiser, schedule),
:func:`_start` (resume or epoch 0), then per epoch :func:`_run_epoch` over :func:`_step` (one
batch: pairs, augmentation, forward, loss, backward) and :func:`_end_epoch` (validation,
checkpoints, metrics.csv). Pairs and batches are drawn in g2cl.sampler, images in g2cl.data.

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

import csv
import math
import os
import random
import time
from contextlib import ExitStack, contextmanager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from geotiles.errors import InputError
from geotiles.index import read_index
from geotiles.neighbours import neighbour_tensors
from geotiles.outputs import OutputExists, atomic_file, check_destination, owned_folder

from .backbones import autocast_dtype
from .checkpoint import (
    capture_rng_state,
    encoder_from_config,
    load_checkpoint,
    restore_rng_state,
    save_checkpoint,
)
from .config import (
    CONFIG_FILE,
    RESUMABLE_OVERRIDES,
    TrainConfig,
    config_from_dict,
    read_config,
    save_config,
    uses_neighbours,
    validate,
)
from .data import (
    AUGMENT_DRAWS,
    PAIR_DRAWS,
    PairTables,
    augment,
    build_image_cache,
    embed_arrays,
    normalise,
    pair_tables,
    randomise_appearance,
)
from .devices import resolve_device
from .losses import GEOGRAPHIC_PARTS, g2cl_loss
from .metrics import recall_at_k, sdm_at_k
from .model import Encoder
from .retrieval import search
from .sampler import AUGMENT_STREAM, PAIR_STREAM, cluster_batches, draw_pairs, epoch_rng

LAST, BEST, METRICS_FILE = "last.pt", "best.pt", "metrics.csv"
VALIDATION_BATCH = 64


class NonFiniteLoss(RuntimeError):
    """Training stopped because a loss was NaN or infinite; the last good checkpoint is kept."""


@dataclass
class Ranks:
    rank: int
    world_size: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.world_size > 1:
            dist.barrier()


@dataclass
class TrainResult:
    out: Path
    encoder: Encoder  # as trained, on the training device
    history: list[dict]  # rank 0: one row per epoch, as in metrics.csv; other ranks: empty
    best_epoch: int | None


# --- processes and devices ----------------------------------------------------------------------


def start_processes(device_name: str) -> Ranks:
    """This process's rank and device; joins the process group when started by torchrun."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    device = torch.device(resolve_device(device_name))
    if device.type == "cuda":
        if world_size > 1:
            device = torch.device("cuda", local_rank)
        torch.cuda.set_device(device)
    if world_size > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return Ranks(dist.get_rank() if world_size > 1 else 0, world_size, device)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def gathered(features: torch.Tensor, ranks: Ranks) -> torch.Tensor:
    """Every rank's features in rank order, differentiable (the backward sums the gradients)."""
    if ranks.world_size == 1:
        return features
    from torch.distributed.nn.functional import all_gather

    return torch.cat(all_gather(features))


# --- schedule -----------------------------------------------------------------------------------


def warmup_cosine(total_steps: int, warmup_steps: int):
    """Multiplier of the base learning rate at a step: linear warm-up, then cosine to 0.

    The horizon is the configured number of epochs, so an interrupted run resumes on the same
    curve; resuming with more epochs than first planned stretches the rest of the cosine.
    """

    def factor(step: int) -> float:
        if step < warmup_steps:
            return (step + 1) / warmup_steps
        progress = (step - warmup_steps) / max(1, total_steps - warmup_steps)
        return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))

    return factor


# --- validation ---------------------------------------------------------------------------------


def validation_metrics(encoder, tables: PairTables, cache: np.ndarray,
                       device: torch.device, progress: bool = False) -> dict[str, float]:
    """Recall@1, Recall@5 and SDM@1 of the validation UAV views (``tables.validates_on``)
    against every satellite tile of every location (distractors included), as DenseUAV's
    protocol ranks them."""
    queries = embed_arrays(encoder, cache, indices=tables.query_images, view="uav",
                           batch_size=VALIDATION_BATCH, device=device, progress=progress)
    gallery = embed_arrays(encoder, cache, indices=tables.gallery_images, view="satellite",
                           batch_size=VALIDATION_BATCH, device=device, progress=progress)
    depth = min(5, len(tables.gallery_images))
    found = search(queries, gallery, k=depth, device=device)
    ranked_rows = tables.gallery_rows[found.indices]
    recall = recall_at_k(ranked_rows, tables.query_rows, ks=sorted({1, depth}))
    sdm = sdm_at_k(tables.lonlat[ranked_rows], tables.lonlat[tables.query_rows], ks=(1,))
    return {"val_recall_1": recall[1], "val_recall_5": recall[depth] if depth == 5 else math.nan,
            "val_sdm_1": sdm[1]}


# --- the metrics file ---------------------------------------------------------------------------


def metric_columns(config: TrainConfig, has_validation: bool) -> list[str]:
    columns = ["epoch", "lr", "loss_total", *(f"loss_{part}" for part in config.parts)]
    columns += [f"{part}_neighbour_share" for part in GEOGRAPHIC_PARTS if part in config.parts]
    if has_validation:
        columns += ["val_recall_1", "val_recall_5", "val_sdm_1"]
    return columns + ["pairs_per_s", "seconds"]


def write_metrics(path: Path, columns: list[str], rows: list[dict]) -> None:
    """The whole CSV rewritten atomically: a resumed run drops rows past its checkpoint."""
    with atomic_file(path) as temporary, open(temporary, "w", newline="") as stream:
        writer = csv.DictWriter(stream, fieldnames=columns, restval="")
        writer.writeheader()
        writer.writerows(rows)


def read_metrics(path: Path, up_to_epoch: int) -> list[dict]:
    if not path.is_file():
        return []
    with open(path, newline="") as stream:
        return [row for row in csv.DictReader(stream) if int(row["epoch"]) <= up_to_epoch]


# --- resuming -----------------------------------------------------------------------------------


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
    resumed = config_from_dict({k: v for k, v in given.items() if k in RESUMABLE_OVERRIDES},
                               config, source="command line")
    validate(resumed, source="command line")
    return resumed


# --- the trainer --------------------------------------------------------------------------------


def train(config: TrainConfig, out: str | os.PathLike, *, resume: bool = False,
          overwrite: bool = False, stop_after: int | None = None,
          progress: bool = False) -> TrainResult:
    """Train (or with ``resume``, continue RUN's last.pt) up to ``config.epochs`` epochs.

    ``stop_after`` ends this invocation after that epoch while keeping the schedule of
    ``config.epochs`` (a time-boxed job; ``resume`` later continues on the same curve).
    Raises InputError for unusable data or settings and NonFiniteLoss if the loss diverges.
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
                    check_destination(out, inputs, overwrite=overwrite)
            return _train(config, out, ranks, resume=resume, stop_after=stop_after,
                          progress=progress and ranks.is_main, claim=claim)
    finally:
        if ranks.world_size > 1 and dist.is_initialized():
            dist.destroy_process_group()


@contextmanager
def _naming_resume(out: Path):
    """An existing run folder: say how to continue it, not only how to replace it."""
    try:
        yield
    except OutputExists:
        raise OutputExists(out, "already holds a run; continue it with --resume "
                                "(resume=True from Python)") from None


@dataclass
class Trainer:
    """What one run trains with: its data, model and optimiser, and where it writes."""

    config: TrainConfig
    out: Path
    ranks: Ranks
    tables: PairTables
    cache: np.ndarray  # decoded images, (N, S, S, 3) uint8
    neighbour_index: np.ndarray
    loss_neighbours: tuple | None  # (index, distance) tensors when a geographic part is on
    encoder: Encoder
    model: torch.nn.Module  # the encoder, or its DDP wrapper
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LambdaLR
    scaler: torch.amp.GradScaler | None
    amp_dtype: torch.dtype | None
    locations_per_batch: int
    local_pairs: slice  # this rank's share of a global batch
    validating: bool  # the run validates (the index has 'val' queries and val_every > 0)
    columns: list[str]


@dataclass
class Progress:
    """Where the run stands: the epochs done, the best score so far, the metrics rows."""

    epoch: int = 0
    best_score: list | None = None
    best_epoch: int | None = None
    history: list[dict] = field(default_factory=list)


def _train(config, out: Path, ranks: Ranks, *, resume, stop_after, progress, claim):
    validate(config, world_size=ranks.world_size)
    if not config.index:
        raise InputError(None, "no index given (--index DIR)")
    checkpoint = load_checkpoint(out / LAST) if resume else None
    trainer = _prepare(config, out, ranks, resume=resume, progress=progress, claim=claim)
    state = _start(trainer, checkpoint, progress)
    last_epoch = min(config.epochs, stop_after) if stop_after is not None else config.epochs
    for epoch in range(state.epoch + 1, last_epoch + 1):
        row = _run_epoch(trainer, epoch, progress)
        _end_epoch(trainer, state, row, final=epoch == last_epoch, progress=progress)
    return TrainResult(out=out, encoder=trainer.encoder, history=state.history,
                       best_epoch=state.best_epoch)


def _prepare(config: TrainConfig, out: Path, ranks: Ranks, *, resume, progress, claim) -> Trainer:
    """The data (pairs, neighbours, the decoded-image cache), the model, the optimiser, the
    schedule and mixed precision; the run folder is claimed once the data checks passed."""
    device = ranks.device
    seed_everything(config.seed)
    index = read_index(config.index)
    tables = pair_tables(index, config)
    neighbour_index, neighbour_distance_m = neighbour_tensors(index)
    locations_per_batch = config.batch_size // config.pairs_per_location
    steps_per_epoch = len(tables.train_rows) // locations_per_batch
    if steps_per_epoch == 0:
        raise InputError(index.root, f"a batch of {config.batch_size} pairs needs "
                         f"{locations_per_batch} training locations, the index has "
                         f"{len(tables.train_rows)}; lower --batch-size")
    encoder = encoder_from_config(config, weights="random" if resume else None).to(device)
    image_size = config.image_size or encoder.input_size
    cache_dir = Path(config.cache_dir) if config.cache_dir else out / "cache"
    claim()
    if ranks.is_main:
        if not resume:
            for stale in (LAST, BEST, METRICS_FILE):
                (out / stale).unlink(missing_ok=True)
        save_config(config, out / CONFIG_FILE)
        cache = build_image_cache(tables.images, image_size, cache_dir, headings=tables.headings,
                                  workers=config.workers, progress=progress)
    ranks.barrier()
    if not ranks.is_main:
        cache = build_image_cache(tables.images, image_size, cache_dir, headings=tables.headings,
                                  workers=config.workers)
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
                   local_pairs, validating, metric_columns(config, validating))


def _start(trainer: Trainer, checkpoint: dict | None, progress: bool) -> Progress:
    """A resumed run's state from its checkpoint; a new run's epoch 0 (the untrained encoder,
    the baseline training must beat) when it validates."""
    state = Progress()
    ranks = trainer.ranks
    metrics_path = trainer.out / METRICS_FILE
    if checkpoint is not None:
        trainer.encoder.load_state_dict(checkpoint["model"])
        trainer.optimizer.load_state_dict(checkpoint["optimizer"])
        trainer.scheduler.load_state_dict(checkpoint["scheduler"])
        if trainer.scaler is not None and checkpoint["scaler"] is not None:
            trainer.scaler.load_state_dict(checkpoint["scaler"])
        restore_rng_state(checkpoint["rng_state"])
        state.epoch = checkpoint["epoch"]
        state.best_score = checkpoint["metrics"].get("best_score")
        state.best_epoch = checkpoint["metrics"].get("best_epoch")
        state.history = read_metrics(metrics_path, state.epoch) if ranks.is_main else []
    elif ranks.is_main and trainer.validating:
        state.history.append({"epoch": 0, **validation_metrics(
            trainer.encoder, trainer.tables, trainer.cache, ranks.device, progress)})
    if ranks.is_main:
        write_metrics(metrics_path, trainer.columns, state.history)
    ranks.barrier()
    return state


def _run_epoch(trainer: Trainer, epoch: int, progress: bool) -> dict:
    """One pass over the training locations; returns the epoch's metrics row (losses averaged)."""
    config = trainer.config
    trainer.model.train()
    batches = cluster_batches(trainer.tables.train_rows, trainer.neighbour_index,
                              locations_per_batch=trainer.locations_per_batch,
                              cluster_size=config.cluster_size, seed=config.seed, epoch=epoch)
    pair_rng = epoch_rng(config.seed, epoch, PAIR_STREAM)
    augment_rng = epoch_rng(config.seed, epoch, AUGMENT_STREAM)
    sums: dict[str, float] = {}
    counts: dict[str, int] = {}
    started = time.perf_counter()
    for step, batch_rows in enumerate(tqdm(batches, desc=f"epoch {epoch}", leave=False,
                                           disable=not progress)):
        losses = _step(trainer, batch_rows, pair_rng, augment_rng, epoch, step)
        for name, value in losses.items():
            value = float(value.detach())
            if not math.isnan(value):  # a share is NaN when no anchor had a negative
                sums[name] = sums.get(name, 0.0) + value
                counts[name] = counts.get(name, 0) + 1
    seconds = time.perf_counter() - started
    row = {"epoch": epoch, "lr": trainer.scheduler.get_last_lr()[0],
           "pairs_per_s": len(batches) * config.batch_size / seconds, "seconds": seconds}
    for name in sums:
        column = name if name.endswith("_neighbour_share") else f"loss_{name}"
        row[column] = sums[name] / counts[name]
    return row


def _batch_images(trainer: Trainer, view_ids: np.ndarray, pair_draws: torch.Tensor,
                  draws: torch.Tensor, appearance_seeds: np.ndarray | None) -> torch.Tensor:
    """This rank's share of one side of a batch: decoded, augmented and normalised."""
    config, device = trainer.config, trainer.ranks.device
    local = trainer.local_pairs
    pixels = np.asarray(trainer.cache[view_ids[local]])
    if appearance_seeds is not None:
        pixels = randomise_appearance(pixels, appearance_seeds[local],
                                      probability=config.appearance_probability,
                                      strength=config.appearance_strength,
                                      colour=config.appearance_colour,
                                      mix=config.appearance_mix,
                                      group=config.pairs_per_location)
    pixels = torch.from_numpy(pixels)
    # Left channels-last after the permute: on a 2-core CPU MobileNetV2 trained about a fifth
    # faster from such a batch than from a contiguous NCHW copy.
    pixels = pixels.to(device, non_blocking=True).permute(0, 3, 1, 2)
    augmented = augment(pixels, pair_draws[local], draws[local],
                        probability=config.augment_probability, jitter=config.jitter,
                        shift=config.augment_shift, turn_deg=config.augment_turn_deg,
                        scale=config.augment_scale)
    return normalise(augmented, trainer.encoder.mean, trainer.encoder.std)


def _step(trainer: Trainer, batch_rows, pair_rng, augment_rng, epoch: int, step: int) -> dict:
    """One optimiser step on one global batch; returns the losses (tensors)."""
    config, ranks, device = trainer.config, trainer.ranks, trainer.ranks.device
    # Every rank draws the whole global batch, so all agree on it; each keeps its share.
    satellite_ids, uav_ids, location_rows = draw_pairs(
        batch_rows, trainer.tables.satellite_of, trainer.tables.uav_of, config.pairs_per_location,
        pair_rng, image_epoch=trainer.tables.image_epoch)
    # One set of pair draws for both sides (mirror, quarter turns), one set per side of the rest.
    pair_draws = torch.from_numpy(augment_rng.random((config.batch_size, PAIR_DRAWS),
                                                     dtype=np.float32))
    draws = torch.from_numpy(augment_rng.random((2, config.batch_size, AUGMENT_DRAWS),
                                                dtype=np.float32))
    seeds = augment_rng.integers(0, 2**63 - 1, size=(2, config.batch_size))
    sides = {"satellite": (0,), "uav": (1,), "both": (0, 1), "off": ()}[config.appearance]
    images = [_batch_images(trainer, ids, pair_draws, draws[side],
                            seeds[side] if side in sides else None)
              for side, ids in enumerate((satellite_ids, uav_ids))]
    location = torch.from_numpy(location_rows).to(device)

    autocast = (torch.autocast(device.type, dtype=trainer.amp_dtype)
                if trainer.amp_dtype is not None else nullcontext())
    local_count = len(images[0])
    with autocast:
        # Both views in one pass, as forward_pair (split: for per-view batch norm).
        embeddings = trainer.model(torch.cat(images), split=local_count)
    satellite = gathered(embeddings[:local_count], ranks)
    uav = gathered(embeddings[local_count:], ranks)
    losses = g2cl_loss(
        satellite, uav, location, *(trainer.loss_neighbours or (None, None)),
        tau=config.tau, alpha=config.alpha, parts=config.parts, symmetric=config.symmetric,
        label_smoothing=config.label_smoothing, margin=config.margin)
    total = losses["total"]
    if not torch.isfinite(total):
        kept = f"{trainer.out / LAST} keeps epoch {epoch - 1}" if epoch > 1 else \
            "no checkpoint was written"
        raise NonFiniteLoss(f"loss is {total.item()} at epoch {epoch}, step {step + 1}; "
                            f"training stopped, {kept}")

    optimizer, scaler = trainer.optimizer, trainer.scaler
    optimizer.zero_grad(set_to_none=True)
    if scaler is not None:
        scaler.scale(total).backward()
        scaler.unscale_(optimizer)
    else:
        total.backward()
    if config.grad_clip is not None:
        torch.nn.utils.clip_grad_norm_(trainer.model.parameters(), config.grad_clip)
    if scaler is not None:
        scaler.step(optimizer)
        scaler.update()
    else:
        optimizer.step()
    trainer.scheduler.step()
    return losses


def _end_epoch(trainer: Trainer, state: Progress, row: dict, *, final: bool, progress: bool) -> None:
    """Rank 0 validates when due, keeps the best score, and writes last.pt (best.pt when the
    validation score improved) and metrics.csv.

    Only 'val' views score a checkpoint. Without them there is no best.pt at all: a fallback on
    the training loss would name a file "best" that no held-out view chose, and the test views
    are never read (g2cl.data.pair_tables)."""
    config, ranks, epoch = trainer.config, trainer.ranks, row["epoch"]
    validating = trainer.validating and (epoch % config.val_every == 0 or final)
    if ranks.is_main:
        if validating:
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
        if progress:
            tqdm.write(_summary(row))
    state.epoch = epoch
    ranks.barrier()


def _summary(row: dict) -> str:
    parts = [f"epoch {row['epoch']}"]
    parts += [f"{key.removeprefix('loss_')} {value:.4f}" for key, value in row.items()
              if key.startswith("loss_") or key.endswith("_share") or key.startswith("val_")]
    parts.append(f"{row['pairs_per_s']:.1f} pairs/s")
    return ", ".join(parts)

