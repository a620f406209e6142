"""Positions: from a search to an estimate (the position, the best-matching locations and a
confidence), and the errors of positions against the truth.

The one place where ranked gallery rows become positions and where metres are counted, shared by
``g2cl evaluate`` (every block of metrics.json), ``localise``, ``track``, the saved galleries and
the benchmarks.

Errors are haversine metres on the project's sphere (:func:`position_errors`). A summary
(:func:`error_summary`) leads with the median and the shares within 5, 10, 20 and 50 m
(:data:`WITHIN_M`), beside the 90th percentile, the mean and the maximum: a few gross errors
dominate a mean. One rule for "within X m" everywhere: an error counts when it is strictly below
X, as DenseUAV's MA@X counts it.

The estimate is the centre of the best gallery image by default (``refine_k = 1``); with
``refine_k`` > 1 it is the similarity-weighted mean of the centres of the ``refine_k`` best,
softmax weights at the training temperature (:func:`g2cl.search.positions.refined_positions`), which our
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

from collections.abc import Iterable
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from geotiles.geodesy import EARTH_RADIUS_M, haversine_m, unit_vectors

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

    from .topk import SearchResult

CONFIDENCE_K = 10


def first_of_location(ranked_location_ids: ArrayLike) -> np.ndarray:
    """(Q, R) mask: True where an image is the best-ranked image of its location in its row."""
    ranked = np.asarray(ranked_location_ids)
    earlier_same = ranked[:, :, None] == ranked[:, None, :]  # [q, i, j]: i and j share a location
    earlier_same &= np.tri(ranked.shape[1], k=-1, dtype=bool)[None]  # keep only j < i
    return ~earlier_same.any(axis=2)


def location_confidence(ranked_location_ids: ArrayLike, scores: ArrayLike, *, temperature: float,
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


def top_locations(ranked_location_ids: ArrayLike, scores: ArrayLike,
                  k: int) -> tuple[np.ndarray, np.ndarray]:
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


def estimates(found: SearchResult, gallery: pd.DataFrame, *, temperature: float, refine_k: int = 1,
              confidence_k: int = CONFIDENCE_K, top_k: int = 0) -> pd.DataFrame:
    """One row per query of a search (``found``: a :class:`g2cl.search.retrieval.SearchResult` of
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


# The distances every error summary reports the share within ("within X m": error < X).
WITHIN_M = (5, 10, 20, 50)
WITHIN_RULE = "an error is within X m when it is strictly below X (DenseUAV's MA@X)"


def refined_positions(ranked_lonlat: ArrayLike, scores: ArrayLike, k: int,
                      temperature: float | None = None) -> np.ndarray:
    """Similarity-weighted mean (Q, 2) of the [lon, lat] of each query's top-``k`` images.

    With a ``temperature`` the weights are the softmax exp((s_i - s_1) / temperature) of the
    scores, the posterior the InfoNCE-trained model assigns at its training temperature: raw
    cosine weights of densely sampled neighbours are nearly equal, which drags the estimate
    towards the centre of the top-k and away from a correct top-1. Without one, the weights are
    the cosine similarities themselves.

    The mean is taken of 3-D unit vectors and projected back to the sphere, so it is right
    across the antimeridian and near the poles, where averaging degrees is not. Negative
    cosine similarities get weight 0 (an image less similar than an unrelated one carries no
    evidence of the position); a query whose top-k all score <= 0 gets its top-1 position.
    Treating geodetic latitude as spherical shifts a mean of points a few hundred metres apart
    by well under a millimetre.
    """
    ranked = np.asarray(ranked_lonlat, dtype=np.float64)
    weights = np.clip(np.asarray(scores, dtype=np.float64), 0.0, None)
    if ranked.ndim != 3 or ranked.shape[2] != 2 or weights.shape != ranked.shape[:2]:
        raise ValueError(f"ranked_lonlat {ranked.shape} must be (Q, R, 2) and scores (Q, R), "
                         f"not {weights.shape}")
    _check_depth([k], ranked.shape[1])
    ranked, weights = ranked[:, :k], weights[:, :k]
    if temperature is not None:
        top = np.asarray(scores, dtype=np.float64)[:, :k]
        weights = np.exp((top - top[:, :1]) / temperature)
    no_evidence = weights.sum(axis=1) <= 0
    weights[no_evidence, 0] = 1.0
    mean = (unit_vectors(ranked[..., 0], ranked[..., 1]) * weights[..., None]).sum(axis=1)
    lon = np.degrees(np.arctan2(mean[:, 1], mean[:, 0]))
    lat = np.degrees(np.arctan2(mean[:, 2], np.hypot(mean[:, 0], mean[:, 1])))
    return np.stack([lon, lat], axis=1)


def position_errors(
    predicted_lonlat: ArrayLike, true_lonlat: ArrayLike, *, earth_radius_m: float = EARTH_RADIUS_M
) -> np.ndarray:
    """Haversine distance in metres (Q,) between predicted and true [lon, lat] positions."""
    predicted = np.asarray(predicted_lonlat, dtype=np.float64)
    true = np.asarray(true_lonlat, dtype=np.float64)
    metres = haversine_m(predicted[:, 0], predicted[:, 1], true[:, 0], true[:, 1])
    return metres * (earth_radius_m / EARTH_RADIUS_M)


def within(errors_m: ArrayLike, metres: float) -> float:
    """The share of errors within ``metres``: strictly below it (the module's one rule)."""
    return float(np.mean(np.asarray(errors_m, dtype=np.float64) < metres))


def error_summary(errors_m: ArrayLike, within_m: Iterable[float] = WITHIN_M) -> dict[str, float]:
    """Mean, median, 90th percentile (numpy's linear interpolation) and maximum in metres, and
    the share :func:`within` each distance of ``within_m`` (``within_5m`` ...)."""
    errors = np.asarray(errors_m, dtype=np.float64)
    summary = {
        "mean_m": float(errors.mean()),
        "median_m": float(np.median(errors)),
        "p90_m": float(np.percentile(errors, 90)),
        "max_m": float(errors.max()),
    }
    summary.update({f"within_{m:g}m": within(errors, m) for m in within_m})
    return summary


def _check_depth(ks, depth: int) -> None:
    too_deep = [k for k in ks if not 1 <= k <= depth]
    if too_deep:
        raise ValueError(f"K = {too_deep[0]} needs rankings of depth 1..{depth}")
