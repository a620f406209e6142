"""What one frame says about each state of the flight filter (:mod:`g2cl.position.hmm`):
its retrieval's emission, and whether a point lies in the prediction's least likely share (the
likelihood of a position fix, which needs the grid, is :func:`g2cl.position.hmm.fix_likelihood`)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from numpy.typing import ArrayLike


def retrieval_likelihood(similarities: ArrayLike, temperature: float, floor: float) -> np.ndarray:
    """(F, N) emission of each frame at each state from (F, N) similarities: softmax at the
    temperature, mixed with a uniform share ``floor``; each row sums to 1."""
    scores = np.asarray(similarities, dtype=np.float64)
    weights = np.exp((scores - scores.max(axis=-1, keepdims=True)) / temperature)
    softmax = weights / weights.sum(axis=-1, keepdims=True)
    return (1.0 - floor) * softmax + floor / scores.shape[-1]


def outside_credible(predicted: np.ndarray, candidates: np.ndarray, gate: float) -> bool:
    """Whether every state of ``candidates`` is among the least likely ``gate`` of ``predicted``:
    the states no more likely than the best candidate hold less than ``gate`` of the mass."""
    best = predicted[candidates].max()
    return bool(predicted[predicted <= best].sum() < gate * predicted.sum())
