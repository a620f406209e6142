"""Augmentation on batches of tensors, and the sensor-gap randomisation of one side's images."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from geotiles.image_effects import to_uint8
from geotiles.sensor_gap import SensorGapRanges, apply_sensor_gap, draw_sensor_gap

PAIR_DRAWS = 3  # per pair: turn the pair?, mirror it?, how many quarter turns
AUGMENT_DRAWS = 8  # per image: augment?, three colour factors, shift x, shift y, turn, scale


def augment(images: Tensor, pair_draws: Tensor, draws: Tensor, *, probability: float,
            jitter: float, shift: float = 0.0, turn_deg: float = 0.0,
            scale: float = 0.0, doubt: tuple[Tensor, float] | None = None) -> Tensor:
    """Geometric and colour augmentation of one side of a batch: uint8 (B, 3, S, S) -> float in
    [0, 1].

    Views are matched north-up, so a view must never be taught to match the mirror image or a
    quarter turn of its tile. The big geometric changes therefore come from ``pair_draws``
    (B, PAIR_DRAWS), which the caller passes identically for the satellite and the UAV side of a
    batch: with chance ``probability`` a pair is mirrored left-right (chance 1/2) and then turned
    by 0-3 quarter turns, both sides alike, so the pair stays a north-up match of a (mirrored,
    turned) world.

    ``draws`` (B, AUGMENT_DRAWS) are each side's own: with chance ``probability`` an image gets
    brightness, contrast and saturation factors in [1 - jitter, 1 + jitter] and a small
    similarity about its centre (shift up to ``shift`` of its side per axis, turn up to
    ``turn_deg``, scale in [1 - scale, 1 + scale]): the heading, position and altitude error
    that a real UAV's view has against its tile. All draws are uniform [0, 1) numbers drawn by
    the caller, so a run augments identically on any device, after a resume, and split over
    DDP ranks.

    ``doubt`` = (draws (B,), degrees): every image first turned about its centre by
    (2 draw - 1) x degrees (borders reflected), whatever ``probability`` chose: the heading error
    of a view embedded at the bearing nearest its true one (``heading_doubt_deg``).
    """
    pair_draws = pair_draws.to(device=images.device, dtype=torch.float32)
    draws = draws.to(device=images.device, dtype=torch.float32)
    x = images.float() / 255.0
    x = _pair_geometry(x, pair_draws, probability)
    if doubt is not None and doubt[1] > 0:
        turns = torch.full((len(x), 4), 0.5, device=images.device)  # no shift, no scale
        turns[:, 2] = doubt[0].to(device=images.device, dtype=torch.float32)
        x = _small_similarity(x, turns, torch.ones(len(x), dtype=torch.bool, device=x.device),
                              shift=0.0, turn_deg=doubt[1], scale=0.0)
    chosen = draws[:, 0] < probability
    if shift > 0 or turn_deg > 0 or scale > 0:
        x = _small_similarity(x, draws[:, 4:8], chosen, shift=shift, turn_deg=turn_deg,
                              scale=scale)
    factors = torch.where(chosen[:, None], 1.0 + jitter * (2.0 * draws[:, 1:4] - 1.0), 1.0)
    return _colour_jitter(x, factors[:, :, None, None, None])


def _pair_geometry(x: Tensor, pair_draws: Tensor, probability: float) -> Tensor:
    """The mirror and quarter turns of each pair (see :func:`augment`)."""
    chosen = pair_draws[:, 0] < probability
    mirror = (chosen & (pair_draws[:, 1] < 0.5))[:, None, None, None]
    turns = torch.where(chosen, (pair_draws[:, 2] * 4).floor().clamp(0, 3), 0.0)
    x = torch.where(mirror, x.flip(-1), x)
    turned = x
    for quarter in (1, 2, 3):
        turned = torch.where((turns == quarter)[:, None, None, None],
                             x.rot90(quarter, dims=(-2, -1)), turned)
    return turned


def _small_similarity(x: Tensor, draws: Tensor, chosen: Tensor, *, shift: float,
                      turn_deg: float, scale: float) -> Tensor:
    """Each chosen image resampled (bilinear, borders reflected) under its own small shift,
    turn and scale about the centre; the others are left untouched."""
    signed = 2.0 * draws - 1.0  # (B, 4) in [-1, 1)
    angle = torch.deg2rad(turn_deg * signed[:, 2])
    factor = 1.0 + scale * signed[:, 3]
    cos, sin = torch.cos(angle) / factor, torch.sin(angle) / factor
    # affine_grid maps output to input coordinates in [-1, 1]: a shift of s sides is 2 s there.
    theta = torch.stack([torch.stack([cos, -sin, 2 * shift * signed[:, 0]], dim=1),
                         torch.stack([sin, cos, 2 * shift * signed[:, 1]], dim=1)], dim=1)
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    moved = F.grid_sample(x, grid, mode="bilinear", padding_mode="reflection",
                          align_corners=False)
    return torch.where(chosen[:, None, None, None], moved, x)


def _colour_jitter(x: Tensor, factors: Tensor) -> Tensor:
    """Brightness, contrast and saturation, as torchvision's colour jitter (fixed order)."""
    brightness, contrast, saturation = factors[:, 0], factors[:, 1], factors[:, 2]
    x = (x * brightness).clamp(0.0, 1.0)
    grey = _luma(x)
    x = ((x - grey.mean(dim=(2, 3), keepdim=True)) * contrast
         + grey.mean(dim=(2, 3), keepdim=True)).clamp(0.0, 1.0)
    grey = _luma(x)
    return ((x - grey) * saturation + grey).clamp(0.0, 1.0)


def randomise_appearance(pixels: np.ndarray, seeds: np.ndarray, *, probability: float,
                         strength: float, group: int = 1, colour: float = 0.0,
                         mix: float = 0.0) -> np.ndarray:
    """A copy of uint8 (N, S, S, 3) images, each given with chance ``probability`` its own
    sensor gap (geotiles.sensor_gap, ranges at ``strength``; with chance ``colour`` within it,
    another sensor's bands and colour processing; with chance ``mix``, a second gap over part of
    the image).

    Rows come in consecutive groups of ``group`` images of one location (a batch's V pairs);
    colour transfer takes its reference from the image's group, i.e. another epoch's tile of
    the same ground when the pairs were drawn epoch first. ``seeds`` (N,): one per image, drawn
    by the caller, from which everything about that image is drawn; a group never straddles two
    DDP ranks, so a run is the same on any device and split over ranks (numpy on the CPU,
    before the images go to the device)."""
    ranges = SensorGapRanges(colour_chance=colour, mix_chance=mix).scaled(strength)
    out = np.array(pixels, dtype=np.uint8, copy=True)
    for row, seed in enumerate(seeds):
        rng = np.random.default_rng(int(seed))
        if rng.random() >= probability:
            continue
        gap = draw_sensor_gap(rng, ranges)
        first = row - row % group
        reference = pixels[first + int(rng.integers(group))].astype(np.float32) / 255.0
        image = pixels[row].astype(np.float32) / 255.0
        out[row] = to_uint8(apply_sensor_gap(image, gap, rng, reference))
    return out


def _luma(x: Tensor) -> Tensor:
    """ITU-R 601 luma (B, 1, H, W), the grey torchvision's colour jitter blends towards."""
    return (0.299 * x[:, 0:1] + 0.587 * x[:, 1:2] + 0.114 * x[:, 2:3])
