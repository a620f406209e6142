"""Evaluation of an encoder on a dataset index (paper 3.4 and 4.1.2, DenseUAV's protocol).

Queries are the UAV views (simulated or real photos) of the query split; the gallery is every
satellite tile of the index, distractor locations included; both as :mod:`g2cl.search.queries` defines
them, with the model's :class:`~g2cl.model.card.Selection`. Every query is ranked against the
gallery by cosine similarity in bounded memory (:func:`g2cl.search.retrieval.search`), and its top
``depth`` images are written to ``rankings.csv`` together with the tables every metric needs
(``queries.csv``, ``gallery.csv``, ``locations.csv``), so :func:`recompute_metrics` rebuilds
``metrics.json`` from the files alone.

AP needs the rank of every gallery image of the query's location, which may lie beyond the
ranking depth; the search computes those ranks exactly, and the per-query AP goes into
``queries.csv`` (``ap``; ``ap_scale_<s>`` for the gallery restricted to scale s).

Breakdowns:
- per altitude: the queries whose ``altitude_m`` rounds to the same whole metre, against the
  full gallery (real photos hover at slightly different heights; simulated and DenseUAV views
  come at exact altitudes). Views without an altitude are grouped as "unknown".
- per scale: every query against the gallery restricted to the satellite tiles of one scale,
  a search of its own (ranked into ``rankings_scale_<s>.csv``), since the best image of one
  scale may lie below the top ``depth`` of the full gallery. Given only when the gallery has
  more than one scale.

Flights: when the index holds simulated flights over the query split, each is also tracked by
:mod:`g2cl.position.track` over the same map (:mod:`g2cl.evaluation.flights`): ``flights.csv`` and a
``flights`` block in metrics.json; the single-view metrics are the same with or without them.
"""

from __future__ import annotations

import os
from collections.abc import Collection
from dataclasses import asdict
from typing import TYPE_CHECKING

import geopandas as gpd
import numpy as np
import pandas as pd

from geotiles.index import Index

from ..model.card import ModelCard, Selection
from ..position.settings import TrackConfig
from ..search.map import SearchMap
from ..search.metrics import average_precision, rankings_frame
from ..search.positions import CONFIDENCE_K, WITHIN_RULE, estimates, position_errors
from ..search.queries import QUERY_SPLIT, query_views
from ..search.retrieval import positives_from_labels, search
from .calibration import calibrate_evaluation
from .files import check_output, write_evaluation
from .flights import flights_block, flights_of_split, track_flights
from .registered import register_evaluation
from .summary import RANKING_DEPTH, REFINE_K, Evaluation, scale_key, summarise

if TYPE_CHECKING:
    import torch

    from ..model.protocols import Embedder
    from ..position.settings import RegisterConfig
    from ..search.gallery import Gallery


def _rank(query_features, gallery_features, query_locations, gallery: pd.DataFrame, depth,
          device):
    """Top-``depth`` search with each query's exact AP and the full rank of its location."""
    positives = positives_from_labels(query_locations, gallery["location_id"].to_numpy())
    found = search(query_features, gallery_features, depth, positives=positives, device=device)
    positions = found.positive_positions
    count = len(gallery)
    first = np.where(positions >= 0, positions, count).min(axis=1, initial=count)
    true_rank = pd.array(first + 1, dtype="Int64")
    true_rank[first == count] = pd.NA  # the gallery has no image of the query's location
    return found, average_precision(positions), true_rank


def evaluate_features(
    queries: pd.DataFrame,
    query_features: np.ndarray | torch.Tensor,
    gallery: gpd.GeoDataFrame,
    gallery_features: np.ndarray | torch.Tensor,
    locations: pd.DataFrame,
    *,
    temperature: float,
    depth: int = RANKING_DEPTH,
    refine_k: int = REFINE_K,
    confidence_k: int = CONFIDENCE_K,
    device: str | torch.device | None = None,
) -> Evaluation:
    """Rank, score and localise every query from its features (no images, no encoder).

    ``queries`` as :func:`query_views` makes it, ``gallery`` as :func:`gallery_tiles` makes
    it, both in the row order of their features; ``locations``: ``location_id, lon, lat``.
    ``temperature`` is the softmax temperature of the confidence (see :mod:`g2cl.position.localise`).
    """
    queries = queries.reset_index(drop=True).copy()
    gallery = gallery.reset_index(drop=True)
    query_locations = queries["location_id"].to_numpy()
    found, queries["ap"], queries["true_rank"] = _rank(
        query_features, gallery_features, query_locations, gallery, depth, device)
    rankings = rankings_frame(queries["query_id"], found.indices, found.scores,
                              gallery["tile_id"], gallery["location_id"])

    scale_rankings = {}
    scales = sorted(gallery["scale"].dropna().unique())
    if len(scales) > 1:
        for scale in scales:
            chosen = np.flatnonzero((gallery["scale"] == scale).fillna(False).to_numpy())
            subset = gallery.iloc[chosen].reset_index(drop=True)
            scale_found, scale_ap, _ = _rank(query_features, gallery_features[chosen],
                                             query_locations, subset, depth, device)
            key = scale_key(scale)
            queries[f"ap_scale_{key}"] = scale_ap
            scale_rankings[key] = rankings_frame(queries["query_id"], scale_found.indices,
                                                 scale_found.scores, subset["tile_id"],
                                                 subset["location_id"])

    locations = pd.DataFrame(locations)[["location_id", "lon", "lat"]].reset_index(drop=True)
    metrics = summarise(rankings, queries, gallery, locations, scale_rankings, refine_k=refine_k,
                        refine_temperature=temperature)
    predictions = _predictions(queries, gallery, found, refine_k=refine_k,
                               temperature=temperature, confidence_k=confidence_k)
    return Evaluation(metrics, rankings, queries, gallery, locations, predictions, scale_rankings)


def _predictions(queries, gallery, found, *, refine_k, temperature, confidence_k) -> pd.DataFrame:
    """One row per query: true position, the refined estimate and the top-1 image."""
    estimate = estimates(found, gallery, temperature=temperature, refine_k=refine_k,
                         confidence_k=confidence_k)
    true_lonlat = queries[["lon", "lat"]].to_numpy(np.float64)
    return pd.DataFrame({
        "query_id": queries["query_id"],
        "location_id": queries["location_id"],
        "altitude_m": queries["altitude_m"],
        "true_lon": true_lonlat[:, 0],
        "true_lat": true_lonlat[:, 1],
        **{column: estimate[column].to_numpy() for column in (
            "lon", "lat", "top1_tile_id", "top1_location_id", "top1_lon", "top1_lat")},
        "error_m": position_errors(estimate[["lon", "lat"]].to_numpy(), true_lonlat),
        "top1_error_m": position_errors(estimate[["top1_lon", "top1_lat"]].to_numpy(), true_lonlat),
        "true_rank": queries["true_rank"],
        "confidence": estimate["confidence"].to_numpy(),
    })


def evaluate(engine: Embedder, index: Index, out_dir: str | os.PathLike, *,
             gallery: Gallery | None = None, selection: Selection | None = None,
             gallery_splits: Collection[str] | None = None,
             query_split: str = QUERY_SPLIT, depth: int = RANKING_DEPTH,
             refine_k: int = REFINE_K, batch_size: int = 64, overwrite: bool = False,
             progress: bool = False, register: RegisterConfig | None = None,
             track: TrackConfig | None = None) -> dict:
    """Embed the query and gallery images of ``index`` with ``engine``
    (:func:`g2cl.deploy.engines.load_engine`), evaluate, write ``out_dir``.

    The model's card says how: each UAV view is turned north-up by its recorded heading when
    the model was trained so, and ``selection`` (default: the card's, the tiles and views the
    model was trained and validated on) picks the queries and the gallery; ``gallery_splits``
    keeps only gallery locations of those splits. ``gallery`` (a
    :class:`g2cl.search.gallery.Gallery` of this model and index) replaces the gallery's
    embedding: only the queries are embedded. ``register``: a
    :class:`g2cl.position.register.RegisterConfig` to also register each query against its
    top-k tiles (``registered.csv``, the ``registered`` block). Flights of the index over the
    query split are tracked too (:mod:`g2cl.evaluation.flights`) with ``track``, a
    :class:`g2cl.position.hmm.TrackConfig` (default: its defaults at the model's temperature).

    Returns the content of ``out_dir/metrics.json``.
    """
    out_dir = check_output(out_dir, overwrite, inputs=[index.root])
    selection = engine.card.selection if selection is None else selection
    queries, used_split = query_views(index, query_split, selection)
    headings = queries["heading_deg"].to_numpy() if engine.card.north_up else None
    query_features = engine.embed_files([index.image_path(p) for p in queries["image"]],
                                        headings=headings, batch_size=batch_size,
                                        progress=progress, view="uav")
    if gallery is not None:
        search_map = SearchMap.from_gallery(gallery, engine, index)
    else:
        search_map = SearchMap.from_index(engine, index, selection=selection,
                                          splits=gallery_splits, batch_size=batch_size,
                                          progress=progress)
    evaluation = evaluate_features(
        queries, query_features, search_map.tiles, search_map.embeddings, index.locations,
        temperature=engine.card.temperature, depth=depth, refine_k=refine_k,
        device=engine.device)
    calibrate_evaluation(engine, index, search_map, evaluation, selection, used_split,
                         batch_size=batch_size, progress=progress)
    if register is not None:
        register_evaluation(evaluation, index, register, north_up=engine.card.north_up,
                            progress=progress)
    sequences, left_out = flights_of_split(index, used_split)
    if sequences:
        config = (track or TrackConfig()).for_model(engine.card)
        evaluation.flights = track_flights(engine, search_map, sequences, config,
                                           calibration=evaluation.calibration,
                                           batch_size=batch_size, progress=progress)
        evaluation.metrics["flights"] = flights_block(evaluation.flights, config, left_out)
    context = evaluation_context(engine.card, queries, search_map.tiles, used_split, selection,
                                 gallery_splits, refine_k)
    if gallery is not None:
        context["gallery"]["folder"] = os.fspath(gallery.folder)
    return write_evaluation(evaluation, out_dir, context, index.image_path)


def evaluation_context(card: ModelCard, queries: pd.DataFrame, gallery: pd.DataFrame,
                       used_split: str | None, selection: Selection,
                       gallery_splits: Collection[str] | None,
                       refine_k: int) -> dict:
    """What metrics.json records beside the metrics: how the queries and the gallery were
    chosen, the estimate, the confidence and the model's image size."""
    queried = set(queries["location_id"])
    gallery_locations = set(gallery["location_id"])
    return {
        "query_split": used_split,
        "query_note": (f"queries are the UAV views of the locations of split {used_split!r}"
                       if used_split else
                       "the index has no split: every UAV view is a query"),
        "gallery": {
            "setting": selection.setting,
            "selection": asdict(selection),
            "splits": list(gallery_splits) if gallery_splits else None,
            "scales": sorted(int(s) for s in gallery["scale"].dropna().unique()),
            "locations": len(gallery_locations),
            "distractor_locations": len(gallery_locations - queried),
        },
        "estimate": f"similarity-weighted mean of the top-{refine_k} gallery image centres",
        "confidence": {"definition": "softmax probability of the top-1 location over the best "
                                     f"score of each distinct location among the top "
                                     f"{CONFIDENCE_K} images", "temperature": card.temperature},
        "within_rule": WITHIN_RULE,
        "image_size": card.image_size,
    }
