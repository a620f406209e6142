"""One epoch of training: its batches, each side's images, the forward pass, the loss and the step."""

from __future__ import annotations

import math
import time
from contextlib import nullcontext

import numpy as np
import torch
from tqdm import tqdm

from ..model.embed import normalise
from .augment import AUGMENT_DRAWS, PAIR_DRAWS, augment, randomise_appearance
from .losses import g2cl_loss
from .processes import gathered
from .sampler import AUGMENT_STREAM, PAIR_STREAM, cluster_batches, draw_pairs, epoch_rng
from .state import LAST, NonFiniteLoss, Trainer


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
                  draws: torch.Tensor, appearance_seeds: np.ndarray | None,
                  doubt: torch.Tensor | None = None) -> torch.Tensor:
    """This rank's share of one side of a batch: decoded, augmented and normalised; ``doubt``
    (the UAV side's, with heading_doubt_deg): each view's uniform draw for its doubt turn."""
    config, device = trainer.config, trainer.ranks.device
    local = trainer.local_pairs
    pixels = np.asarray(trainer.cache[view_ids[local]])
    doubt = None if doubt is None else doubt[local]
    if doubt is not None and trainer.ground is not None:
        pixels, doubt = trainer.ground.turned(view_ids[local], pixels, doubt,
                                              config.heading_doubt_deg)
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
                        scale=config.augment_scale,
                        doubt=None if doubt is None else (doubt, config.heading_doubt_deg))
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
    # Drawn only when on, after the rest, so that runs without it draw exactly as before.
    doubt = (torch.from_numpy(augment_rng.random(config.batch_size, dtype=np.float32))
             if config.heading_doubt_deg > 0 else None)
    sides = {"satellite": (0,), "uav": (1,), "both": (0, 1), "off": ()}[config.appearance]
    images = [_batch_images(trainer, ids, pair_draws, draws[side],
                            seeds[side] if side in sides else None, doubt if side == 1 else None)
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
