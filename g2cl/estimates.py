"""From a search to an estimate: the position, the best-matching locations and a confidence.

The one place where ranked gallery rows become positions, shared by ``g2cl evaluate``,
``localise``, the saved galleries and the tracker's input.

The estimate is the centre of the best gallery image by default (``refine_k = 1``); with
``refine_k`` > 1 it is the similarity-weighted mean of the centres of the ``refine_k`` best,
softmax weights at the training temperature (:func:`g2cl.metrics.refined_positions`), which our
evaluations found no better (see the README).

Confidence is the probability of the top-1 location under a softmax, at the training
temperature tau, over the best score of each *distinct* location among the ``confidence_k``
best gallery images: ``1 / sum_j exp((s_j - s_1) / tau)``. It is 1 when one location clearly
wins and 1/L when L locations tie. Scores are grouped by location first because a location has
several gallery images (scales, epochs) that agree with each other; softmaxing over images
would let a location's own images compete and cap the confidence of a certain match near
1 / (images per location). tau is the scale the encoder was trained to separate scores at, so
the probability means what the loss meant by it.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from .metrics import refined_positions

CONFIDENCE_K = 10


def first_of_location(ranked_location_ids) -> np.ndarray:
    """(Q, R) mask: True where an image is the best-ranked image of its location in its row."""
    ranked = np.asarray(ranked_location_ids)
    earlier_same = ranked[:, :, None] == ranked[:, None, :]  # [q, i, j]: i and j share a location
    earlier_same &= np.tri(ranked.shape[1], k=-1, dtype=bool)[None]  # keep only j < i
    return ~earlier_same.any(axis=2)


def location_confidence(ranked_location_ids, scores, *, temperature: float,
                        k: int = CONFIDENCE_K) -> np.ndarray:
    """Confidence (Q,) of each query's top-1 location; see the module notes for the definition."""
    if temperature <= 0:
        raise ValueError(f"temperature must be positive, not {temperature}")
    ranked = np.asarray(ranked_location_ids)[:, :k]
    scores = np.asarray(scores, dtype=np.float64)[:, :k]
    distinct = first_of_location(ranked)
    # Scores are sorted, so column 0 holds s_1 and every exponent is <= 0: no overflow.
    terms = np.where(distinct, np.exp((scores - scores[:, :1]) / temperature), 0.0)
    return 1.0 / terms.sum(axis=1)


def top_locations(ranked_location_ids, scores, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The first ``k`` distinct locations of each row with their best score, (Q, k) each.

    Rows with fewer than ``k`` distinct locations are padded with '' and NaN.
    """
    ranked = np.asarray(ranked_location_ids)
    scores = np.asarray(scores, dtype=np.float64)
    distinct = first_of_location(ranked)
    ids = np.full((len(ranked), k), "", dtype=object)
    best = np.full((len(ranked), k), np.nan)
    for row in range(len(ranked)):
        columns = np.flatnonzero(distinct[row])[:k]
        ids[row, : len(columns)] = ranked[row, columns]
        best[row, : len(columns)] = scores[row, columns]
    return ids, best


def estimates(found, gallery: pd.DataFrame, *, temperature: float, refine_k: int = 1,
              confidence_k: int = CONFIDENCE_K, top_k: int = 0) -> pd.DataFrame:
    """One row per query of a search (``found``: a :class:`g2cl.retrieval.SearchResult` of
    gallery rows; ``gallery``: ``tile_id, location_id, lon, lat`` of each row).

    Columns: ``lon, lat`` (the estimate), ``top1_tile_id``, ``top1_location_id``, ``top1_lon``,
    ``top1_lat``, ``confidence`` and, with ``top_k``, ``location_1, score_1 ...
    location_{top_k}, score_{top_k}``: the first distinct locations and their best scores.
    """
    shape = found.indices.shape  # the depth may be less than asked for: a small gallery
    ranked = gallery[["tile_id", "location_id", "lon", "lat"]].iloc[found.indices.reshape(-1)]
    ranked_location = ranked["location_id"].to_numpy().reshape(shape)
    ranked_lonlat = ranked[["lon", "lat"]].to_numpy(np.float64).reshape(*shape, 2)
    estimate = refined_positions(ranked_lonlat, found.scores, min(refine_k, shape[1]), temperature)
    table = pd.DataFrame({
        "lon": estimate[:, 0],
        "lat": estimate[:, 1],
        "top1_tile_id": ranked["tile_id"].to_numpy().reshape(shape)[:, 0],
        "top1_location_id": ranked_location[:, 0],
        "top1_lon": ranked_lonlat[:, 0, 0],
        "top1_lat": ranked_lonlat[:, 0, 1],
        "confidence": location_confidence(ranked_location, found.scores,
                                          temperature=temperature, k=confidence_k),
    })
    if top_k:
        ids, best = top_locations(ranked_location, found.scores, top_k)
        for column in range(top_k):
            table[f"location_{column + 1}"] = ids[:, column]
            table[f"score_{column + 1}"] = best[:, column]
    return table
