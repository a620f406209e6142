"""Distances and batch-hard mining, kept apart from the losses that consume them.

Everything takes plain tensors: a (B, D) feature matrix and a (B,) integer label (the location
index), so it can be checked against hand-made numbers.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

# Squared distances below this are treated as exact zeros: the square root's slope is infinite
# at 0, and at that point (an anchor against itself, or two identical features) no direction is
# preferred, so a zero gradient is the right sub-gradient.
_ZERO_SQUARED_DISTANCE = 1e-12


def pairwise_distances(features: Tensor) -> Tensor:
    """(B, B) Euclidean distances of eq. (2), plain (not squared).

    Built from the Gram matrix so that a batch of 128 x 768 costs one matrix product instead of
    a (B, B, D) difference tensor; rounding can push a squared distance slightly below zero,
    hence the clamp, and the diagonal is set to exactly zero for the same reason.
    """
    squared_norms = (features * features).sum(dim=1)
    squared = squared_norms[:, None] + squared_norms[None, :] - 2.0 * features @ features.T
    squared = squared.clamp_min(0.0).fill_diagonal_(0.0)
    nonzero = squared > _ZERO_SQUARED_DISTANCE
    return torch.where(nonzero, squared.clamp_min(_ZERO_SQUARED_DISTANCE).sqrt(), 0.0)


@dataclass(frozen=True)
class HardestPairs:
    """Per anchor: its hardest positive and hardest negative (eq. 5).

    ``valid`` marks anchors that have both; for the others the distances are 0 (so arithmetic on
    them stays finite) and must be masked out by the caller.
    """

    positive_distance: Tensor
    negative_distance: Tensor
    negative_index: Tensor
    valid: Tensor


def batch_hard(distances: Tensor, labels: Tensor, *, self_is_positive: bool) -> HardestPairs:
    """Farthest same-label sample and nearest other-label sample of every anchor.

    ``self_is_positive`` decides whether an anchor counts as its own positive (distance 0). With
    it, every anchor has a positive; without it, an anchor whose label is unique in the batch has
    none and is not valid.
    """
    same_label = labels[:, None] == labels[None, :]
    positive_mask = same_label.clone()
    if not self_is_positive:
        positive_mask.fill_diagonal_(False)
    negative_mask = ~same_label

    positive_distance = torch.where(positive_mask, distances, -torch.inf).max(dim=1).values
    negative_distance, negative_index = torch.where(negative_mask, distances, torch.inf).min(dim=1)
    valid = positive_mask.any(dim=1) & negative_mask.any(dim=1)
    return HardestPairs(
        positive_distance=torch.where(valid, positive_distance, 0.0),
        negative_distance=torch.where(valid, negative_distance, 0.0),
        negative_index=negative_index,
        valid=valid,
    )
