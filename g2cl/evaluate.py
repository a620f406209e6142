"""Evaluation of an encoder on a dataset index (paper 3.4 and 4.1.2, DenseUAV's protocol).

Queries are the UAV views (simulated or real photos) of the query split; the gallery is every
satellite tile of the index, distractor locations included; both as :mod:`g2cl.queries` defines
them, with the model's :class:`~g2cl.queries.Selection`. Every query is ranked against the
gallery by cosine similarity in bounded memory (:func:`g2cl.retrieval.search`), and its top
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
:mod:`g2cl.track` on the same embeddings (:mod:`g2cl.evaluate_flights`): ``flights.csv`` and a
``flights`` block in metrics.json; the single-view metrics are the same with or without them.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field
import json
from pathlib import Path

import geopandas as gpd
import numpy as np
import pandas as pd
import pyogrio
import torch

from geotiles.errors import InputError
from geotiles.index import Index
from geotiles.outputs import check_destination, staged_folder

from .evaluate_flights import FLIGHTS_FILE, flights_block, flights_of_split, track_flights
from .export import (
    plot_error_cdf,
    plot_error_map,
    plot_recall_curve,
    results_layers,
    write_csv,
    write_json,
    write_results_gpkg,
)
from .estimates import CONFIDENCE_K, estimates
from .metrics import (
    average_precision,
    localisation_errors,
    metrics_from_rankings,
    rankings_frame,
    recall_at_k,
)
from .queries import QUERY_SPLIT, Selection, gallery_tiles, query_views, saved_tiles
from .retrieval import positives_from_labels, search
from .track import TrackConfig

RANKING_DEPTH = 100
REFINE_K = 5
METRICS_FILE = "metrics.json"
RESULTS_FILE = "results.gpkg"
PLOT_FILES = ("errors_map.png", "error_cdf.png", "recall_at_k.png")
_ID_COLUMNS = {"query_id": str, "tile_id": str, "location_id": str}


@dataclass
class Evaluation:
    """Everything one evaluation writes; the tables are the files' contents."""

    metrics: dict
    rankings: pd.DataFrame
    queries: pd.DataFrame
    gallery: gpd.GeoDataFrame
    locations: pd.DataFrame
    predictions: pd.DataFrame
    scale_rankings: dict[str, pd.DataFrame] = field(default_factory=dict)
    registered: pd.DataFrame | None = None  # registered.csv, with --register
    flights: pd.DataFrame | None = None  # flights.csv, when the index holds flights to track


def scale_key(scale) -> str:
    return str(int(scale))


def altitude_key(altitude_m: float) -> str:
    return "unknown" if not np.isfinite(altitude_m) else str(int(round(altitude_m)))


def _numeric_first(key: str):
    return (0, int(key)) if key != "unknown" else (1, 0)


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
    query_features,
    gallery: gpd.GeoDataFrame,
    gallery_features,
    locations: pd.DataFrame,
    *,
    temperature: float,
    depth: int = RANKING_DEPTH,
    refine_k: int = REFINE_K,
    confidence_k: int = CONFIDENCE_K,
    device=None,
) -> Evaluation:
    """Rank, score and localise every query from its features (no images, no encoder).

    ``queries`` as :func:`query_views` makes it, ``gallery`` as :func:`gallery_tiles` makes
    it, both in the row order of their features; ``locations``: ``location_id, lon, lat``.
    ``temperature`` is the softmax temperature of the confidence (see :mod:`g2cl.localise`).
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
        gallery_features = torch.as_tensor(gallery_features)
        for scale in scales:
            chosen = np.flatnonzero((gallery["scale"] == scale).fillna(False).to_numpy())
            subset = gallery.iloc[chosen].reset_index(drop=True)
            scale_found, scale_ap, _ = _rank(query_features,
                                             gallery_features[torch.from_numpy(chosen)],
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
        "error_m": localisation_errors(estimate[["lon", "lat"]].to_numpy(), true_lonlat),
        "top1_error_m": localisation_errors(estimate[["top1_lon", "top1_lat"]].to_numpy(), true_lonlat),
        "true_rank": queries["true_rank"],
        "confidence": estimate["confidence"].to_numpy(),
    })


def summarise(rankings, queries, gallery, locations, scale_rankings, *, refine_k=REFINE_K,
              refine_temperature=None) -> dict:
    """All metrics, with the per-altitude and per-scale breakdowns, from the written tables.

    The one function that both :func:`evaluate_features` and :func:`recompute_metrics` call,
    so the file and the recomputation cannot drift apart; each part is
    :func:`g2cl.metrics.metrics_from_rankings` on a subset of the tables.
    """
    def compute(ranks, query_rows, gallery_rows, ap_column):
        table = query_rows[["query_id", "location_id", "lon", "lat"]].assign(
            ap=query_rows[ap_column].to_numpy())
        return metrics_from_rankings(ranks, table, gallery_rows, locations, refine_k=refine_k,
                                     refine_temperature=refine_temperature)

    metrics = compute(rankings, queries, gallery, "ap")
    keys = queries["altitude_m"].map(altitude_key)
    metrics["by_altitude"] = {
        key: compute(rankings[rankings["query_id"].isin(rows["query_id"])], rows, gallery, "ap")
        for key, rows in sorted(queries.groupby(keys), key=lambda group: _numeric_first(group[0]))
    }
    gallery_scales = gallery["scale"].map(lambda s: "" if pd.isna(s) else scale_key(s))
    metrics["by_scale"] = {
        key: compute(scale_rankings[key], queries, gallery[gallery_scales == key],
                     f"ap_scale_{key}")
        for key in sorted(scale_rankings, key=int)
    }
    return metrics


def check_output(out_dir: str | os.PathLike, overwrite: bool, inputs=()) -> Path:
    """The output directory after the ownership rules (:mod:`geotiles.outputs`); makes nothing:
    the evaluation is built in a staging folder and appears whole, or not at all."""
    return check_destination(out_dir, inputs, overwrite=overwrite)


def write_evaluation(evaluation: Evaluation, out_dir: str | os.PathLike, context: dict,
                     image_path=None) -> dict:
    """Write every output into ``out_dir``; returns the metrics.json content.

    ``context`` (how the sets were chosen) is added to metrics.json beside the metrics;
    ``image_path`` (``Index.image_path``) finds the tile images drawn under the error map. All files
    are written into a staging folder that replaces ``out_dir`` whole when they are complete
    (the caller has applied the ownership rules with :func:`check_output`).
    """
    from .register import REGISTERED_FILE, registered_layer  # OpenCV: not at module import

    out_dir = Path(out_dir)
    scale_files = {key: f"rankings_scale_{key}.csv" for key in evaluation.scale_rankings}
    files = {"rankings": "rankings.csv", "queries": "queries.csv", "gallery": "gallery.csv",
             "locations": "locations.csv", "rankings_by_scale": scale_files,
             "results": RESULTS_FILE, "plots": list(PLOT_FILES)}
    if evaluation.registered is not None:
        files["registered"] = REGISTERED_FILE
    if evaluation.flights is not None:
        files["flights"] = FLIGHTS_FILE
    content = {**evaluation.metrics, **context, "files": files}
    gallery_columns = ["tile_id", "location_id", "lon", "lat", "scale", "epoch", "location"]
    predictions = evaluation.predictions
    with staged_folder(out_dir, "g2cl evaluate", overwrite=True) as folder:
        stage = folder.joinpath
        write_csv(evaluation.rankings, stage(files["rankings"]))
        for key, name in scale_files.items():
            write_csv(evaluation.scale_rankings[key], stage(name))
        write_csv(evaluation.queries, stage(files["queries"]))
        write_csv(pd.DataFrame(evaluation.gallery[gallery_columns]), stage(files["gallery"]))
        write_csv(evaluation.locations, stage(files["locations"]))
        if evaluation.registered is not None:
            write_csv(evaluation.registered, stage(files["registered"]))
        if evaluation.flights is not None:
            write_csv(evaluation.flights, stage(files["flights"]))
        results = stage(RESULTS_FILE)
        write_results_gpkg(results_layers(predictions, evaluation.gallery), results)
        if evaluation.registered is not None:
            pyogrio.write_dataframe(registered_layer(evaluation.registered), results,
                                    layer="registered", driver="GPKG")
        error_map, error_cdf, recall_plot = PLOT_FILES
        plot_error_map(stage(error_map), predictions, evaluation.gallery, image_path)
        plot_error_cdf(stage(error_cdf), {
            "top-1 image centre": predictions["top1_error_m"].to_numpy(),
            f"refined (top-{evaluation.metrics['conventions']['refine_k']})":
                predictions["error_m"].to_numpy(),
        })
        plot_recall_curve(stage(recall_plot), _recall_curve(evaluation))
        write_json(content, stage(METRICS_FILE))
    return content


def _recall_curve(evaluation: Evaluation) -> dict[int, float]:
    depth = evaluation.metrics["ranking_depth"]
    ranked = evaluation.rankings.sort_values(["query_id", "rank"])
    ranked_locations = ranked["location_id"].to_numpy().reshape(-1, depth)
    query_locations = (evaluation.queries.set_index("query_id")
                       .loc[ranked["query_id"].to_numpy()[::depth], "location_id"].to_numpy())
    return recall_at_k(ranked_locations, query_locations, range(1, depth + 1))


def read_tables(eval_dir: str | os.PathLike) -> dict:
    """The tables of an evaluation directory, ids read as strings."""
    eval_dir = Path(eval_dir)

    def read(name):
        path = eval_dir / name
        if not path.is_file():
            raise InputError(path, "missing from the evaluation directory")
        return pd.read_csv(path, dtype=_ID_COLUMNS, keep_default_na=False,
                           na_values={"altitude_m": [""], "scale": [""], "lon": [""],
                                      "lat": [""], "true_rank": [""]})

    scale_rankings = {
        path.stem.removeprefix("rankings_scale_"): read(path.name)
        for path in sorted(eval_dir.glob("rankings_scale_*.csv"))
    }
    return {"rankings": read("rankings.csv"), "queries": read("queries.csv"),
            "gallery": read("gallery.csv"), "locations": read("locations.csv"),
            "scale_rankings": scale_rankings}


def recompute_metrics(eval_dir: str | os.PathLike, *, refine_k: int = REFINE_K,
                      refine_temperature: float | None = None) -> dict:
    """The metrics of an evaluation directory recomputed from its CSV files alone (and, unless
    given, the refinement temperature that metrics.json records among its conventions)."""
    tables = read_tables(eval_dir)
    if refine_temperature is None:
        written = json.loads((Path(eval_dir) / METRICS_FILE).read_text())
        refine_temperature = written["conventions"].get("refine_temperature")
    return summarise(tables["rankings"], tables["queries"], tables["gallery"],
                     tables["locations"], tables["scale_rankings"], refine_k=refine_k,
                     refine_temperature=refine_temperature)


def evaluate(
    encoder,
    index: Index,
    out_dir: str | os.PathLike,
    *,
    image_size: int,
    temperature: float,
    north_up: bool = True,
    selection: Selection | None = None,
    gallery_splits=None,
    query_split: str = QUERY_SPLIT,
    depth: int = RANKING_DEPTH,
    refine_k: int = REFINE_K,
    batch_size: int = 64,
    device: str = "cpu",
    overwrite: bool = False,
    progress: bool = False,
    register=None,
    saved_gallery=None,
    track=None,
) -> dict:
    """Embed the query and gallery images of ``index``, evaluate, write ``out_dir``.

    ``encoder``: a torch Encoder, or a :class:`g2cl.engines.Engine` (onnxruntime).
    ``north_up``: turn each UAV view north-up by its recorded heading, as the model was trained
    (``TrainConfig.north_up``). ``selection`` (:class:`g2cl.queries.Selection`, from the
    model's config: ``Selection.of(config)``) keeps the tiles and views the model was trained
    and validated on. ``register``: a :class:`g2cl.register.RegisterConfig` to also
    register each query against its top-k tiles (``registered.csv``, the ``registered`` block).
    ``saved_gallery`` (a :class:`g2cl.gallery.Gallery` of this model and index) replaces the
    gallery's embedding: only the queries are embedded. Flights of the index over the query
    split are tracked too (:mod:`g2cl.evaluate_flights`) with ``track``, a
    :class:`g2cl.track.TrackConfig` (default: its defaults at ``temperature``).

    Returns the content of ``out_dir/metrics.json``.
    """
    from .data import embed_images
    from .engines import Engine

    out_dir = check_output(out_dir, overwrite, inputs=[index.root])
    queries, used_split = query_views(index, query_split, selection)

    def embed(paths, view, headings=None):
        if isinstance(encoder, Engine):
            return encoder.embed_files(paths, headings=headings, batch_size=batch_size,
                                       progress=progress, view=view)
        return embed_images(encoder, paths, image_size=image_size, headings=headings,
                            batch_size=batch_size, device=device, progress=progress, view=view)

    headings = queries["heading_deg"].to_numpy() if north_up else None
    query_features = embed([index.image_path(p) for p in queries["image"]], "uav", headings)
    if saved_gallery is not None:
        gallery, gallery_features = saved_tiles(index, saved_gallery), saved_gallery.embeddings
    else:
        gallery = gallery_tiles(index, selection, splits=gallery_splits)
        gallery_features = embed([index.image_path(p) for p in gallery["location"]], "satellite")
    evaluation = evaluate_features(
        queries, query_features, gallery, gallery_features, index.locations,
        temperature=temperature, depth=depth, refine_k=refine_k, device=device,
    )
    if register is not None:
        register_evaluation(evaluation, index, register, north_up=north_up, progress=progress)
    sequences, left_out = flights_of_split(index, used_split)
    if sequences:
        track = track or TrackConfig(temperature=temperature)
        frame_features = [embed(s.images, "uav", s.heading_deg if north_up else None)
                          for s in sequences]
        evaluation.flights = track_flights(sequences, frame_features, gallery, gallery_features,
                                           index, track)
        evaluation.metrics["flights"] = flights_block(evaluation.flights, track, left_out)
    queried = set(queries["location_id"])
    gallery_locations = set(gallery["location_id"])
    context = {
        "query_split": used_split,
        "query_note": (f"queries are the UAV views of the locations of split {used_split!r}"
                       if used_split else
                       "the index has no split: every UAV view is a query"),
        "gallery": {
            "setting": (selection or Selection()).setting,
            "selection": asdict(selection or Selection()),
            "splits": list(gallery_splits) if gallery_splits else None,
            "scales": sorted(int(s) for s in gallery["scale"].dropna().unique()),
            "locations": len(gallery_locations),
            "distractor_locations": len(gallery_locations - queried),
        },
        "estimate": f"similarity-weighted mean of the top-{refine_k} gallery image centres",
        "confidence": {"definition": "softmax probability of the top-1 location over the best "
                                     f"score of each distinct location among the top "
                                     f"{CONFIDENCE_K} images", "temperature": temperature},
        "image_size": image_size,
    }
    if saved_gallery is not None:
        context["gallery"]["folder"] = os.fspath(saved_gallery.folder)
    return write_evaluation(evaluation, out_dir, context, index.image_path)


def register_evaluation(evaluation: Evaluation, index: Index, config, *, north_up: bool,
                        progress: bool) -> None:
    """Register every query against its top-k tiles: ``evaluation.registered`` and the
    ``registered`` block of its metrics (the retrieval metrics stay as they are)."""
    from .register import (RERANKED_RECALL_KS, TileCache, register_queries, registered_metrics,
                           registered_table, uav_views)

    depth = evaluation.metrics["ranking_depth"]
    gallery = evaluation.gallery
    row_of = pd.Series(np.arange(len(gallery)), index=gallery["tile_id"].to_numpy())
    # rankings.csv is query-major in the queries' order (g2cl.metrics.rankings_frame).
    ranked = row_of.loc[evaluation.rankings["tile_id"].to_numpy()].to_numpy().reshape(-1, depth)
    views = uav_views(index, evaluation.queries["query_id"])
    if not north_up:
        views["heading_deg"] = np.nan
    found = register_queries(views, TileCache(index, gallery, config), ranked, progress=progress)
    evaluation.registered = registered_table(evaluation.queries, gallery, ranked, found,
                                             max(config.k, *RERANKED_RECALL_KS))
    evaluation.metrics["registered"] = registered_metrics(evaluation.registered, k=config.k,
                                                          matcher=config.matcher)
