"""Headings over a flight: each frame's prior, retrieval over its hypotheses, and the heading a
registered frame measured carried to its unregistered neighbours.

Consecutive frames agree on heading far better than a compass does: a compass off by a constant
offset, or reversed on a leg, is off alike on the frames around a registered one. So the
correction a registration measured (its heading minus the frame's compass) is carried to the
frames within :data:`CARRY_FRAMES` of it that did not register, nearest first; those frames
are embedded again at their corrected heading (one bearing, no flip: the correction has been
measured) and registered again. A frame with no registered frame within reach keeps its prior.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .heading import DEFAULT_SIGMA_DEG, DEFAULT_TURNS, HeadingPriors, wrap_deg

if TYPE_CHECKING:
    from ..model.protocols import Embedder
    from ..search.map import SearchMap
    from .sequences import Sequence

# A survey leg at 1 frame per 2 s and 5-15 m/s is 10-30 frames: 3 frames either side stays on
# the leg around a registered frame, where a reversed compass is reversed alike.
CARRY_FRAMES = 3
# The corrected heading's sigma: a registration measures rotation to about a degree; the
# vehicle may turn a little between frames.
CARRIED_SIGMA_DEG = 10.0


@dataclass(frozen=True)
class PriorSettings:
    """How the heading priors of a call are made: ``unknown`` (no prior, ``turns`` bearings per
    image), else a prior of ``sigma_deg`` around each image's heading, covering 180 deg flips
    when ``flips``."""

    sigma_deg: float = DEFAULT_SIGMA_DEG
    flips: bool = True
    turns: int = DEFAULT_TURNS
    unknown: bool = False

    def priors(self, headings: np.ndarray, *, north_up: bool = True) -> HeadingPriors:
        """One prior per heading (NaN: used as it is, as ``--unrotated`` says; a model not
        trained north-up uses every image as it is)."""
        headings = np.asarray(headings, np.float64)
        if not north_up:
            return HeadingPriors(np.full(len(headings), np.nan), np.zeros(len(headings)),
                                 flips=self.flips, turns=self.turns)
        if self.unknown:
            return HeadingPriors.unknown(len(headings), turns=self.turns)
        return HeadingPriors(headings, np.where(np.isfinite(headings), self.sigma_deg, 0.0),
                             flips=self.flips, turns=self.turns)


def hypothesis_features(engine: Embedder, images: list, priors: HeadingPriors, *, batch_size: int,
                        progress: bool) -> tuple[np.ndarray, np.ndarray]:
    """(features (F, R, D) at each frame's bearings, their score offsets (F, R))."""
    from ..search.rotations import embed_hypotheses, hypothesis_bias

    features = embed_hypotheses(engine, images, priors.hypotheses(), batch_size=batch_size,
                                progress=progress)
    return features, hypothesis_bias(priors.log_weights(), features.shape[1],
                                     engine.card.temperature)


def hypothesis_similarities(features: np.ndarray, bias: np.ndarray,
                            search_map: SearchMap) -> tuple[np.ndarray, np.ndarray]:
    """(location ids, (F, N) each frame's best similarity to each location over its bearings,
    offset by their log prior): :func:`g2cl.position.hmm.location_similarities` per bearing."""
    from .hmm import location_similarities

    ids, best = None, None
    for r in range(features.shape[1]):
        ids, scores = location_similarities(np.ascontiguousarray(features[:, r]),
                                            search_map.embeddings,
                                            search_map.tiles["location_id"])
        scores = scores + np.float32(bias[:, r])[:, None]
        best = scores if best is None else np.maximum(best, scores)
    return ids, best


def ranked_rows(features: np.ndarray, bias: np.ndarray, search_map: SearchMap, k: int,
                device: str | None) -> np.ndarray:
    """(F, k) gallery rows of each frame, best bearing first (exact search)."""
    from ..search.rotations import search_hypotheses

    def exact(queries, depth):
        return search_map.search(queries, depth, use_faiss=False, device=device)

    return search_hypotheses(exact, features, k, bias)[0].indices


def carried_headings(turned_by: np.ndarray, corrected: np.ndarray, registered: np.ndarray,
                     reach: int = CARRY_FRAMES) -> np.ndarray:
    """Per frame that did not register, its heading corrected as its nearest registered frame
    within ``reach`` frames was (the earlier one on a tie); NaN for the others. ``turned_by``:
    each frame's prior heading (NaN: none, whose correction is the measured heading itself)."""
    turned_by = np.asarray(turned_by, np.float64)
    registered = np.asarray(registered, bool)
    base = np.where(np.isfinite(turned_by), turned_by, 0.0)
    correction = wrap_deg(np.asarray(corrected, np.float64) - base)
    out = np.full(len(turned_by), np.nan)
    done = np.flatnonzero(registered)
    if not len(done):
        return out
    for frame in np.flatnonzero(~registered):
        gaps = np.abs(done - frame)
        nearest = done[np.argmin(gaps)]  # argmin takes the first, i.e. the earlier, on a tie
        if gaps.min() <= reach:
            out[frame] = float(wrap_deg(base[frame] + correction[nearest])) % 360.0
    return out


def subset(sequence: Sequence, rows: np.ndarray, headings: np.ndarray) -> Sequence:
    """The frames ``rows`` of ``sequence``, with ``headings`` as theirs."""
    rows = np.asarray(rows)
    return dataclasses.replace(
        sequence, frame_ids=[sequence.frame_ids[r] for r in rows],
        images=[sequence.images[r] for r in rows], time_s=sequence.time_s[rows],
        heading_deg=np.asarray(headings, np.float64), altitude_m=sequence.altitude_m[rows],
        true_lonlat=sequence.true_lonlat[rows],
        fixes=None if sequence.fixes is None else sequence.fixes[rows])
