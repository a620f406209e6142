"""The G2CL trainer, readable top to bottom: data, model, optimiser, the epoch loop, checkpoints.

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
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from geotiles.errors import InputError
from geotiles.index import read_index
from geotiles.neighbours import neighbour_tensors
from geotiles.outputs import OutputExists, check_destination, owned_folder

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
    PairTables,
    augment,
    build_image_cache,
    embed_arrays,
    normalise,
    pair_tables,
)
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
    if device_name == "auto":
        device_name = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(device_name)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise InputError(None, f"device {device_name!r} asked for, but CUDA is not available")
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
    """Recall@1, Recall@5 and SDM@1 of the test locations' UAV views against every satellite
    tile of every location (distractors included), as DenseUAV's protocol ranks them."""
    queries = embed_arrays(encoder, cache, indices=tables.query_images,
                           batch_size=VALIDATION_BATCH, device=device, progress=progress)
    gallery = embed_arrays(encoder, cache, indices=tables.gallery_images,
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
    tmp = path.with_name(f".{path.name}.partial")
    with open(tmp, "w", newline="") as stream:
        writer = csv.DictWriter(stream, fieldnames=columns, restval="")
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)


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
        raise OutputExists(out, "already holds a run; continue it with --resume") from None


def _train(config, out: Path, ranks: Ranks, *, resume, stop_after, progress, claim):
    validate(config, world_size=ranks.world_size)
    if not config.index:
        raise InputError(None, "no index given (--index DIR)")
    checkpoint = load_checkpoint(out / LAST) if resume else None
    device = ranks.device

    # data: which images each location has, its neighbours, and the decoded-image cache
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

    # model, optimiser, schedule, mixed precision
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

    start_epoch, best_score, best_epoch = 0, None, None
    metrics_path = out / METRICS_FILE
    validating_run = tables.has_validation and config.val_every > 0
    columns = metric_columns(config, validating_run)
    history: list[dict] = []
    if checkpoint is not None:
        encoder.load_state_dict(checkpoint["model"])
        optimizer.load_state_dict(checkpoint["optimizer"])
        scheduler.load_state_dict(checkpoint["scheduler"])
        if scaler is not None and checkpoint["scaler"] is not None:
            scaler.load_state_dict(checkpoint["scaler"])
        restore_rng_state(checkpoint["rng_state"])
        start_epoch = checkpoint["epoch"]
        best_score = checkpoint["metrics"].get("best_score")
        best_epoch = checkpoint["metrics"].get("best_epoch")
        history = read_metrics(metrics_path, start_epoch) if ranks.is_main else []
    elif ranks.is_main and validating_run:
        # Epoch 0: the untrained (ImageNet-only) encoder, the baseline training must beat.
        history.append({"epoch": 0, **validation_metrics(encoder, tables, cache, device, progress)})
    if ranks.is_main:
        write_metrics(metrics_path, columns, history)
    ranks.barrier()

    last_epoch = min(config.epochs, stop_after) if stop_after is not None else config.epochs
    for epoch in range(start_epoch + 1, last_epoch + 1):
        model.train()
        batches = cluster_batches(tables.train_rows, neighbour_index,
                                  locations_per_batch=locations_per_batch,
                                  cluster_size=config.cluster_size, seed=config.seed, epoch=epoch)
        pair_rng = epoch_rng(config.seed, epoch, PAIR_STREAM)
        augment_rng = epoch_rng(config.seed, epoch, AUGMENT_STREAM)
        sums: dict[str, float] = {}
        counts: dict[str, int] = {}
        started = time.perf_counter()
        for step, batch_rows in enumerate(tqdm(batches, desc=f"epoch {epoch}", leave=False,
                                               disable=not progress)):
            # Every rank draws the whole global batch, so all agree on it; each keeps its share.
            satellite_ids, uav_ids, location_rows = draw_pairs(
                batch_rows, tables.satellite_of, tables.uav_of, config.pairs_per_location,
                pair_rng)
            draws = torch.from_numpy(augment_rng.random((2, config.batch_size, AUGMENT_DRAWS),
                                                        dtype=np.float32))
            images = []
            for view_ids, view_draws in ((satellite_ids, draws[0]), (uav_ids, draws[1])):
                pixels = torch.from_numpy(np.asarray(cache[view_ids[local_pairs]]))
                # Left channels-last after the permute: on a 2-core CPU MobileNetV2 trained
                # about a fifth faster from such a batch than from a contiguous NCHW copy.
                pixels = pixels.to(device, non_blocking=True).permute(0, 3, 1, 2)
                images.append(normalise(
                    augment(pixels, view_draws[local_pairs], probability=config.augment_probability,
                            jitter=config.jitter), encoder.mean, encoder.std))
            location = torch.from_numpy(location_rows).to(device)

            autocast = (torch.autocast(device.type, dtype=amp_dtype) if amp_dtype is not None
                        else nullcontext())
            with autocast:
                embeddings = model(torch.cat(images))  # both views in one pass, as forward_pair
            local_count = len(images[0])
            satellite = gathered(embeddings[:local_count], ranks)
            uav = gathered(embeddings[local_count:], ranks)
            losses = g2cl_loss(
                satellite, uav, location, *(loss_neighbours or (None, None)),
                tau=config.tau, alpha=config.alpha, parts=config.parts,
                symmetric=config.symmetric, label_smoothing=config.label_smoothing,
                margin=config.margin)
            total = losses["total"]
            if not torch.isfinite(total):
                kept = f"{out / LAST} keeps epoch {epoch - 1}" if epoch > 1 else \
                    "no checkpoint was written"
                raise NonFiniteLoss(f"loss is {total.item()} at epoch {epoch}, step {step + 1}; "
                                    f"training stopped, {kept}")

            optimizer.zero_grad(set_to_none=True)
            if scaler is not None:
                scaler.scale(total).backward()
                scaler.unscale_(optimizer)
            else:
                total.backward()
            if config.grad_clip is not None:
                torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
            if scaler is not None:
                scaler.step(optimizer)
                scaler.update()
            else:
                optimizer.step()
            scheduler.step()

            for name, value in losses.items():
                value = float(value.detach())
                if not math.isnan(value):  # a share is NaN when no anchor had a negative
                    sums[name] = sums.get(name, 0.0) + value
                    counts[name] = counts.get(name, 0) + 1
        seconds = time.perf_counter() - started

        row = {"epoch": epoch, "lr": scheduler.get_last_lr()[0],
               "pairs_per_s": len(batches) * config.batch_size / seconds, "seconds": seconds}
        for name in sums:
            column = name if name.endswith("_neighbour_share") else f"loss_{name}"
            row[column] = sums[name] / counts[name]
        validating = validating_run and (epoch % config.val_every == 0 or epoch == last_epoch)
        if ranks.is_main:
            if validating:
                row.update(validation_metrics(encoder, tables, cache, device, progress))
            score = ((row["val_recall_1"], row["val_sdm_1"]) if validating
                     else (-row["loss_total"],) if not validating_run else None)
            improved = score is not None and (best_score is None or tuple(score) > tuple(best_score))
            if improved:
                best_score, best_epoch = list(score), epoch
            state = dict(model=model, optimizer=optimizer, scheduler=scheduler, epoch=epoch,
                         config=config, rng_state=capture_rng_state(), scaler=scaler,
                         metrics={**row, "best_score": best_score, "best_epoch": best_epoch})
            save_checkpoint(out / LAST, **state)
            if improved:
                save_checkpoint(out / BEST, **state)
            history.append(row)
            write_metrics(metrics_path, columns, history)
            if progress:
                tqdm.write(_summary(row))
        ranks.barrier()
    return TrainResult(out=out, encoder=encoder, history=history, best_epoch=best_epoch)


def _summary(row: dict) -> str:
    parts = [f"epoch {row['epoch']}"]
    parts += [f"{key.removeprefix('loss_')} {value:.4f}" for key, value in row.items()
              if key.startswith("loss_") or key.endswith("_share") or key.startswith("val_")]
    parts.append(f"{row['pairs_per_s']:.1f} pairs/s")
    return ", ".join(parts)

