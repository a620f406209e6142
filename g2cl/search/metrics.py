"""Retrieval and localisation metrics, computed as University-1652 and DenseUAV compute them.

Everything is plain numpy over rankings, so any number in a metrics file can be recomputed from
the rankings table alone (see :func:`metrics_from_rankings` for what that table can and cannot
reproduce). Fractions are returned in [0, 1], not percent.

Conventions, each chosen to match the published evaluation code:
- Recall@K (University-1652's CMC): a query counts when any of its top K gallery images belongs
  to its location. A query whose location has no gallery image counts as a miss and its AP is 0,
  because University-1652 skips such a query but still divides by the number of all queries.
- AP (University-1652's ``compute_mAP``): over all G_q gallery images of the query's location at
  0-based positions r_1 < ... < r_n, AP = sum_i (1/n) (p_before_i + p_at_i) / 2, with
  p_at_i = i / (r_i + 1) and p_before_i = (i - 1) / r_i (1 when r_i = 0): the trapezoid between
  the precision just before and at each recall step.
- SDM@K (DenseUAV's ``evaluateDistance.py``): sum_i w_i exp(-s d_i) / sum_i w_i over the top K,
  w_i = 1 - (i - 1) / K, s = 5000, d_i the plain Euclidean distance in degrees between the
  [lon, lat] of the i-th retrieved image's location and the query's location. DenseUAV casts the
  coordinates to float32 before subtracting; near longitude 120 a float32 step is 7.6e-6 degrees
  (about 0.7 m), which moves single exp(-s d) terms by up to about 2 %, so the float32 cast is
  the default here and ``coordinate_dtype=np.float64`` gives the unrounded value.
- Localisation error: haversine metres on the project's sphere
  (``geotiles.geodesy.EARTH_RADIUS_M``, the IUGG mean radius 6,371,008.8 m). DenseUAV used the
  WGS84 equatorial radius 6,378,137 m (0.11 % longer metres); pass
  ``earth_radius_m=DENSEUAV_EARTH_RADIUS_M`` to reproduce its MA@m exactly. MA@m, the share
  "within m metres", counts errors strictly below m, as DenseUAV does.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from geotiles.errors import InputError
from geotiles.geodesy import EARTH_RADIUS_M

from .positions import (
    _check_depth,
    error_summary,
    position_errors,
    refined_positions,
)

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

SDM_SCALE = 5000.0
DENSEUAV_EARTH_RADIUS_M = 6_378_137.0
RECALL_KS = (1, 5, 10)
SDM_KS = (1, 3, 5, 10)
RANKING_COLUMNS = ("query_id", "rank", "tile_id", "location_id", "score")


def first_hit_positions(ranked_location_ids: ArrayLike, query_location_ids: ArrayLike) -> np.ndarray:
    """0-based position of the first gallery image of the query's own location, -1 if none.

    ``ranked_location_ids`` (Q, R): the location id of each query's retrieved images in rank
    order; ``query_location_ids`` (Q,).
    """
    ranked = np.asarray(ranked_location_ids)
    query = np.asarray(query_location_ids)
    if ranked.ndim != 2 or query.shape != (ranked.shape[0],):
        raise ValueError(f"rankings {ranked.shape} and query ids {query.shape} do not match")
    hits = ranked == query[:, None]
    return np.where(hits.any(axis=1), hits.argmax(axis=1), -1)


def recall_at_k(ranked_location_ids: ArrayLike, query_location_ids: ArrayLike,
                ks: Sequence[int] = RECALL_KS) -> dict[int, float]:
    """Recall@K for each K in ``ks``: the share of queries with a correct image in the top K."""
    first_hit = first_hit_positions(ranked_location_ids, query_location_ids)
    depth = np.asarray(ranked_location_ids).shape[1]
    _check_depth(ks, depth)
    return {k: float(np.mean((first_hit >= 0) & (first_hit < k))) for k in ks}


def average_precision(positive_positions: ArrayLike) -> np.ndarray:
    """University-1652 AP of each query from its positives' 0-based positions (Q, P).

    Rows may be padded with -1 and need not be sorted; a row with no positive has AP 0.
    """
    positions = np.asarray(positive_positions, dtype=np.int64)
    if positions.ndim != 2:
        raise ValueError(f"positive_positions must be (queries, positives), not {positions.shape}")
    count = (positions >= 0).sum(axis=1)
    # Padding sorts last, so a row's i-th smallest position r_i lands in column i.
    ranks = np.sort(np.where(positions >= 0, positions, np.iinfo(np.int64).max), axis=1)
    found_before = np.arange(positions.shape[1])[None, :]
    valid = found_before < count[:, None]
    ranks = np.where(valid, ranks, 1).astype(np.float64)
    precision_at = (found_before + 1) / (ranks + 1)
    precision_before = np.where(ranks == 0, 1.0, found_before / np.maximum(ranks, 1))
    trapezoids = np.where(valid, (precision_before + precision_at) / 2, 0.0)
    return np.divide(trapezoids.sum(axis=1), count, out=np.zeros(len(count)), where=count > 0)


def sdm_at_k(
    ranked_lonlat: ArrayLike,
    query_lonlat: ArrayLike,
    ks: Sequence[int] = SDM_KS,
    *,
    scale: float = SDM_SCALE,
    coordinate_dtype: type[np.floating] = np.float32,
) -> dict[int, float]:
    """DenseUAV's SDM@K averaged over queries, for each K in ``ks``.

    ``ranked_lonlat`` (Q, R, 2): [lon, lat] in degrees of the location of each retrieved image,
    in rank order; ``query_lonlat`` (Q, 2): the query's location. ``coordinate_dtype`` is the
    precision the coordinates are cast to before differencing (float32 as in DenseUAV; see the
    module notes). The exponential is written exp(-s d) where DenseUAV writes 1 / exp(s d): the
    same value to one float32 rounding, without overflowing to inf for distant images.
    """
    ranked = np.asarray(ranked_lonlat, dtype=np.float64)
    query = np.asarray(query_lonlat, dtype=np.float64)
    if ranked.ndim != 3 or ranked.shape[2] != 2 or query.shape != (ranked.shape[0], 2):
        raise ValueError(f"ranked_lonlat {ranked.shape} and query_lonlat {query.shape} "
                         "must be (Q, R, 2) and (Q, 2)")
    _check_depth(ks, ranked.shape[1])
    offsets = ranked.astype(coordinate_dtype) - query.astype(coordinate_dtype)[:, None, :]
    distance_deg = np.sqrt((offsets * offsets).sum(axis=2))
    closeness = np.exp(-distance_deg * coordinate_dtype(scale)).astype(np.float64)
    result = {}
    for k in ks:
        weights = 1.0 - np.arange(k) / k
        result[k] = float(np.mean(closeness[:, :k] @ weights / weights.sum()))
    return result


def rankings_frame(
    query_ids: ArrayLike, indices: ArrayLike, scores: ArrayLike, gallery_tile_ids: ArrayLike,
    gallery_location_ids: ArrayLike
) -> pd.DataFrame:
    """The rankings table (one row per query and rank, ranks from 1) from a search's top-K."""
    indices = np.asarray(indices)
    query_count, depth = indices.shape
    flat = indices.reshape(-1)
    return pd.DataFrame({
        "query_id": np.repeat(np.asarray(query_ids), depth),
        "rank": np.tile(np.arange(1, depth + 1), query_count),
        "tile_id": np.asarray(gallery_tile_ids)[flat],
        "location_id": np.asarray(gallery_location_ids)[flat],
        "score": np.asarray(scores, dtype=np.float64).reshape(-1),
    })


def metrics_from_rankings(rankings: pd.DataFrame, queries: pd.DataFrame, gallery: pd.DataFrame,
                          locations: pd.DataFrame, *, refine_k: int = 5,
                          refine_temperature: float | None = None,
                          earth_radius_m: float = EARTH_RADIUS_M,
                          source: str | os.PathLike | None = None) -> dict:
    """Every metric of a retrieval run from its rankings table and the coordinate tables.

    - ``rankings``: columns ``query_id, rank, tile_id, location_id, score``, ranks 1..R for every
      query (R = 100 or the gallery size), as :func:`rankings_frame` makes them.
    - ``queries``: ``query_id, location_id, lon, lat`` (the true position of each UAV view) and,
      optionally, ``ap``: the query's AP computed at search time (:func:`average_precision` of
      ``g2cl.search.retrieval.search(..., positives=...)``'s positions).
    - ``gallery``: ``tile_id, location_id, lon, lat`` (image centre) of every gallery image.
    - ``locations``: ``location_id, lon, lat`` (location centres, which SDM measures between).

    The rankings alone reproduce Recall@K up to R, SDM@K up to R and both localisation errors.
    AP needs the position of every gallery image of the query's location, which may lie beyond
    rank R; it is therefore the mean of ``queries.ap`` when that column is present, otherwise it
    is computed from the rankings when every query's positives all appear in them, and otherwise
    it is reported as None (``ap_source`` says which).

    Localisation: ``top1`` is the top-1 image's centre; ``refined_top{refine_k}`` the
    similarity-weighted mean of the top ``refine_k`` centres (:func:`refined_positions`, softmax
    weights at ``refine_temperature`` when given); both against the query's own lon/lat. Ids are
    compared as given: read a rankings CSV with ``dtype={"query_id": str, "tile_id": str,
    "location_id": str}`` when the tables hold strings.
    ``source`` names the rankings file in errors. Raises :class:`InputError` when a table lacks a
    column, repeats an id, or disagrees with another (a query, tile or location one of them
    lacks, a query of the queries table without rankings, a tile filed under another location).
    """
    joined = _joined(rankings, queries, gallery, locations, source)
    depth = joined.tile_lonlat.shape[1]
    recall_ks = [k for k in RECALL_KS if k <= depth]
    sdm_ks = [k for k in SDM_KS if k <= depth]
    refine_k = min(refine_k, depth)
    ap, ap_source = _ap(joined.queries, joined.gallery, joined.ranked_location,
                        joined.query_location)
    true_lonlat = joined.queries[["lon", "lat"]].to_numpy(dtype=np.float64)
    top1 = position_errors(joined.tile_lonlat[:, 0], true_lonlat, earth_radius_m=earth_radius_m)
    refined = position_errors(
        refined_positions(joined.tile_lonlat, joined.scores, refine_k, refine_temperature),
        true_lonlat, earth_radius_m=earth_radius_m)
    metrics = {"queries": len(joined.queries), "gallery_images": len(joined.gallery),
               "ranking_depth": depth}
    metrics.update({f"recall@{k}": v for k, v in recall_at_k(
        joined.ranked_location, joined.query_location, recall_ks).items()})
    metrics.update({"ap": ap, "ap_source": ap_source})
    metrics.update({f"sdm@{k}": v for k, v in sdm_at_k(
        joined.ranked_location_lonlat, joined.query_location_lonlat, sdm_ks).items()})
    metrics["localisation"] = {"top1": error_summary(top1),
                               f"refined_top{refine_k}": error_summary(refined)}
    metrics["conventions"] = {"earth_radius_m": earth_radius_m, "sdm_scale": SDM_SCALE,
                              "sdm_coordinate_dtype": "float32", "refine_k": refine_k,
                              "refine_temperature": refine_temperature}
    return metrics


@dataclass
class _Joined:
    """The tables of :func:`metrics_from_rankings` checked against each other and joined: per
    query (in the rankings' order) its row, its location, and per rank the tile's and the
    location's lon/lat."""

    queries: pd.DataFrame
    gallery: pd.DataFrame
    scores: np.ndarray
    ranked_location: np.ndarray
    query_location: np.ndarray
    tile_lonlat: np.ndarray
    ranked_location_lonlat: np.ndarray
    query_location_lonlat: np.ndarray


def _joined(rankings, queries, gallery, locations, source) -> _Joined:
    ranked = _ranked(rankings, source)
    gallery = _by_id(gallery, "tile_id", ("location_id", "lon", "lat"), "gallery", source)
    locations = _by_id(locations, "location_id", ("lon", "lat"), "locations", source)
    queries = _by_id(queries, "query_id", ("location_id", "lon", "lat"), "queries", source)
    query_ids, tile_ids = ranked.query_ids, ranked.tile_ids
    _require_known(query_ids, queries.index, "query_id", "queries", source)
    unranked = ~queries.index.isin(query_ids)
    if unranked.any():
        raise InputError(source, f"query {queries.index[unranked][0]!r} has no rankings")
    _require_known(tile_ids.reshape(-1), gallery.index, "tile_id", "gallery", source)
    queries = queries.loc[query_ids]
    ranked_gallery = gallery.loc[tile_ids.reshape(-1)]
    ranked_location = ranked_gallery["location_id"].to_numpy().reshape(tile_ids.shape)
    disagree = ranked_location != ranked.location_ids
    if disagree.any():
        row, column = np.argwhere(disagree)[0]
        raise InputError(source, f"query {query_ids[row]!r} rank {column + 1}: location_id "
                                 f"{ranked.location_ids[row, column]!r} differs from the "
                                 f"gallery's {ranked_location[row, column]!r}")
    query_location = queries["location_id"].to_numpy()
    _require_known(query_location, locations.index, "location_id", "locations", source)
    _require_known(ranked_location.reshape(-1), locations.index, "location_id", "locations",
                   source)
    location_lonlat = locations[["lon", "lat"]].astype(np.float64)
    shape = (*tile_ids.shape, 2)
    return _Joined(
        queries, gallery, ranked.scores, ranked_location, query_location,
        ranked_gallery[["lon", "lat"]].to_numpy(np.float64).reshape(shape),
        location_lonlat.loc[ranked_location.reshape(-1)].to_numpy().reshape(shape),
        location_lonlat.loc[query_location].to_numpy())


def _by_id(frame: pd.DataFrame, key: str, columns, name: str, source) -> pd.DataFrame:
    lacking = [c for c in (key, *columns) if c not in frame.columns]
    if lacking:
        raise InputError(source, f"the {name} table lacks the column(s) {', '.join(lacking)}")
    ids = frame[key]
    if ids.duplicated().any():
        raise InputError(source, f"{key} {ids[ids.duplicated()].iloc[0]!r} occurs more than once "
                                 f"in the {name} table")
    return frame.set_index(key)


@dataclass
class _Ranked:
    """The rankings table as (Q, R) arrays, rows in the order of ``query_ids``."""

    query_ids: np.ndarray
    tile_ids: np.ndarray
    location_ids: np.ndarray
    scores: np.ndarray


def _require_known(ids: np.ndarray, known: pd.Index, key: str, name: str, source) -> None:
    # A hash lookup: np.isin on object arrays loops over `known` (minutes at DenseUAV size).
    unknown = ~pd.Index(ids).isin(known)
    if unknown.any():
        raise InputError(source, f"{key} {ids[unknown][0]!r} is not in the {name} table")


def _ranked(rankings: pd.DataFrame, source) -> _Ranked:
    """Every query must have each rank 1..R exactly once, the same R for all."""
    lacking = [c for c in RANKING_COLUMNS if c not in rankings.columns]
    if lacking:
        raise InputError(source, f"the rankings table lacks the column(s) {', '.join(lacking)}")
    if rankings.empty:
        raise InputError(source, "the rankings table has no rows")
    ordered = rankings.sort_values(["query_id", "rank"], kind="stable")
    groups = ordered.groupby("query_id", sort=False)
    position = groups.cumcount().to_numpy() + 1
    size = groups["rank"].transform("size").to_numpy()
    depth = int(size.max())
    wrong = (ordered["rank"].to_numpy() != position) | (size != depth)
    if wrong.any():
        query_id = ordered["query_id"].iloc[int(np.argmax(wrong))]
        raise InputError(source, f"query {query_id!r} does not have each rank 1..{depth} "
                                 "exactly once")
    return _Ranked(
        ordered["query_id"].to_numpy()[::depth],
        *(ordered[c].to_numpy().reshape(-1, depth) for c in ("tile_id", "location_id", "score")),
    )


def _ap(queries, gallery, ranked_location, query_location):
    """Mean AP and where it came from: the search's per-query values, the rankings, or nowhere."""
    if "ap" in queries.columns:
        return float(queries["ap"].to_numpy(dtype=np.float64).mean()), "search"
    gallery_images = gallery["location_id"].value_counts()
    positives_per_query = gallery_images.reindex(query_location, fill_value=0).to_numpy()
    hits = ranked_location == query_location[:, None]
    if not np.array_equal(hits.sum(axis=1), positives_per_query):
        return None, None
    width = int(positives_per_query.max(initial=0))
    positions = np.full((len(query_location), width), -1, dtype=np.int64)
    for row in range(len(query_location)):
        found = np.flatnonzero(hits[row])
        positions[row, : len(found)] = found
    return float(average_precision(positions).mean()), "rankings"
