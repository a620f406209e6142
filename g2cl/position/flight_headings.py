"""Headings over a flight: each frame's prior, retrieval over its hypotheses, and the heading a
registered frame measured carried to its unregistered neighbours.

Consecutive frames agree on heading far better than a compass does: a vehicle flying a leg
keeps its heading, while its compass is off by an offset, by noise that differs frame to frame,
or by 180 deg on a reversed leg. So the heading a registration measured is carried to the
frames within :data:`CARRY_FRAMES` of it that did not register (nearest first), turned only
where the compass says the vehicle turned (:data:`TURN_DEG`); those frames are embedded again
at the carried heading and registered again, with their own sigma and flips (the nearest
registered frame may lie across a turn). A frame with no registered frame within reach keeps
its prior.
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
# Rounds of carrying: a frame registered by the carry carries its heading further.
CARRY_ROUNDS = 8
# Below this change of compass between two frames the vehicle is taken to fly straight (the
# change is the compass's noise); at or above it, to turn by that much (a survey's turn onto
# the cross-over is 90 deg).
TURN_DEG = 45.0


@dataclass(frozen=True)
class PriorSettings:
    """How the heading priors of a call are made: ``unknown`` (no prior, ``turns`` bearings per
    image), else a prior of ``sigma_deg`` around each image's heading, covering 180 deg flips
    when ``flips``."""

    sigma_deg: float = DEFAULT_SIGMA_DEG
    flips: bool = True
    turns: int = DEFAULT_TURNS
    unknown: bool = False

    def priors(self, headings: np.ndarray, sigmas: np.ndarray | None = None, *,
               north_up: bool = True) -> HeadingPriors:
        """One prior per heading, of ``sigmas`` (per image, NaN: ``sigma_deg``); a NaN heading
        is used as it is, as ``--unrotated`` says, and a model not trained north-up uses every
        image as it is."""
        headings = np.asarray(headings, np.float64)
        if not north_up:
            return HeadingPriors(np.full(len(headings), np.nan), np.zeros(len(headings)),
                                 flips=self.flips, turns=self.turns)
        if self.unknown:
            return HeadingPriors.unknown(len(headings), turns=self.turns)
        spread = np.full(len(headings), np.nan) if sigmas is None else np.asarray(sigmas, float)
        spread = np.where(np.isfinite(spread), spread, self.sigma_deg)
        return HeadingPriors(headings, np.where(np.isfinite(headings), spread, 0.0),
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
                device: str | None, *, near: tuple[float, float] | None = None,
                radius_m: float | None = None) -> np.ndarray:
    """(F, C) gallery rows each frame is registered against (exact search, within ``radius_m``
    of ``near`` if given): :func:`g2cl.search.rotations.candidate_rows`."""
    from ..search.rotations import candidate_rows

    def exact(queries, depth):
        return search_map.search(queries, depth, near=near, radius_m=radius_m, use_faiss=False,
                                 device=device)

    return candidate_rows(exact, features, k, bias)


def carried_headings(turned_by: np.ndarray, corrected: np.ndarray, registered: np.ndarray,
                     reach: int = CARRY_FRAMES, *, flips: bool = True,
                     later: bool = False) -> np.ndarray:
    """Per frame that did not register, the heading its nearest registered frame within
    ``reach`` frames measured (on a tie the earlier one, or with ``later`` the later one: a
    frame between two legs may belong to either), turned by as much as the compass
    turned between the two where that is a turn (:data:`TURN_DEG` or more; with ``flips`` a
    reversal of the compass alone is not one); NaN for the other frames. ``turned_by``: each
    frame's prior heading (NaN: none; the neighbour's heading is then carried as it is)."""
    turned_by = np.asarray(turned_by, np.float64)
    registered = np.asarray(registered, bool)
    measured = np.asarray(corrected, np.float64)
    out = np.full(len(turned_by), np.nan)
    done = np.flatnonzero(registered)
    if not len(done):
        return out
    for frame in np.flatnonzero(~registered):
        gaps = np.abs(done - frame)
        if gaps.min() > reach:
            continue
        # argmin takes the first, i.e. the earlier, on a tie; reversed, the later.
        nearest = done[len(done) - 1 - np.argmin(gaps[::-1])] if later else done[np.argmin(gaps)]
        turn = float(wrap_deg(turned_by[frame] - turned_by[nearest]))
        if not np.isfinite(turn):
            turn = 0.0
        if flips:  # a compass reversed on one of the two frames only: not a turn
            turn = float(wrap_deg(2 * turn)) / 2
        out[frame] = (measured[nearest] + (turn if abs(turn) >= TURN_DEG else 0.0)) % 360.0
    return out


def subset(sequence: Sequence, rows: np.ndarray, headings: np.ndarray) -> Sequence:
    """The frames ``rows`` of ``sequence``, with ``headings`` as theirs."""
    rows = np.asarray(rows)
    return dataclasses.replace(
        sequence, frame_ids=[sequence.frame_ids[r] for r in rows],
        images=[sequence.images[r] for r in rows], time_s=sequence.time_s[rows],
        heading_deg=np.asarray(headings, np.float64), altitude_m=sequence.altitude_m[rows],
        true_lonlat=sequence.true_lonlat[rows],
        fixes=None if sequence.fixes is None else sequence.fixes[rows],
        off_map=None if sequence.off_map is None else sequence.off_map[rows])
