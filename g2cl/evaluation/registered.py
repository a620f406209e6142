"""Evaluation with registration: registered.csv, the `registered` block of metrics.json and the
`registered` layer of results.gpkg."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # for annotations; the functions that use pandas import it themselves
    import geopandas as gpd
    import pandas as pd

    from ..position.settings import RegisterConfig
import pandas as pd

from geotiles.index import Index

from ..position.views import TIMING_COLUMNS
from .summary import Evaluation

REGISTERED_FILE = "registered.csv"
REGISTERED_WITHIN_M = (1, 2, 5, 10, 20, 50)
RERANKED_RECALL_KS = (1, 5)


def registered_table(queries: pd.DataFrame, gallery: pd.DataFrame, ranked_rows: np.ndarray,
                     registrations: pd.DataFrame, recall_depth: int) -> pd.DataFrame:
    """One row per query of registered.csv: truth, the estimate and where it came from
    (``source``: 'registered', or 'retrieval top-1' when nothing registered), the fit, the
    re-ranked locations (the first ``recall_depth``) and the stage timings.

    ``queries``: query_id, location_id, lon, lat (truth); ``ranked_rows``: (Q, D) gallery rows
    in retrieval order; ``registrations``: :func:`register_queries`' table.
    """
    import pandas as pd

    from ..search.positions import position_errors

    queries = queries.reset_index(drop=True)
    gallery = gallery.reset_index(drop=True)
    ranked_rows = np.asarray(ranked_rows)
    top1 = gallery.iloc[ranked_rows[:, 0]]
    registered = registrations["registered"].to_numpy(bool)
    lon = np.where(registered, registrations["lon"], top1["lon"])
    lat = np.where(registered, registrations["lat"], top1["lat"])
    truth = queries[["lon", "lat"]].to_numpy(np.float64)
    winner = registrations["tile_row"].to_numpy()
    table = pd.DataFrame({
        "query_id": queries["query_id"],
        "location_id": queries["location_id"],
        "true_lon": truth[:, 0],
        "true_lat": truth[:, 1],
        "registered": registered,
        "source": np.where(registered, "registered", "retrieval top-1"),
        "lon": lon,
        "lat": lat,
        "error_m": position_errors(np.column_stack([lon, lat]), truth),
        "top1_error_m": position_errors(top1[["lon", "lat"]].to_numpy(np.float64), truth),
        "tile_id": np.where(registered, gallery["tile_id"].to_numpy()[winner], ""),
        "tile_location_id": np.where(registered, gallery["location_id"].to_numpy()[winner], ""),
    })
    for column in ("inliers", "matches", "inlier_share", "heading_correction_deg", "scale"):
        table[column] = registrations[column].to_numpy()
    table["altitude_estimate_m"] = registrations["altitude_m"].to_numpy()
    table["failure"] = registrations["failure"].to_numpy()
    locations = gallery["location_id"].to_numpy()
    for position in range(recall_depth):
        table[f"reranked_location_{position + 1}"] = [
            locations[_reranked(head, rows)[position]] if position < len(rows) else ""
            for head, rows in zip(registrations["reranked_rows"], ranked_rows)]
    for column in TIMING_COLUMNS:
        table[column] = registrations[column].to_numpy()
    return table


def _reranked(head: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """A whole ranking whose first len(head) rows are replaced by their re-ranked order."""
    return np.concatenate([np.asarray(head), rows[len(head):]])


def registered_metrics(table: pd.DataFrame, *, k: int, matcher: str,
                       against: str = "tiles") -> dict:
    """The `registered` block of metrics.json from registered.csv's table alone."""
    from ..search.positions import error_summary

    registered = table["registered"].to_numpy(bool)
    truth = table["location_id"].to_numpy()
    ranked = table[[f"reranked_location_{n}" for n in range(1, max(RERANKED_RECALL_KS) + 1)]]
    ranked = ranked.to_numpy()
    block = {
        "k": k,
        "matcher": matcher,
        "registered_on": against,
        "queries": len(table),
        "registration_rate": float(registered.mean()),
        "estimate": "the registered position where a tile registered, else the retrieval "
                    "top-1 tile centre (registered.csv's `source` says which)",
        "localisation": error_summary(table["error_m"], REGISTERED_WITHIN_M),
        "localisation_registered_only": (error_summary(table.loc[registered, "error_m"],
                                                       REGISTERED_WITHIN_M)
                                         if registered.any() else None),
        "retrieval_top1_localisation": error_summary(table["top1_error_m"], REGISTERED_WITHIN_M),
        "median_ms": {column: float(table[column].median()) for column in TIMING_COLUMNS},
    }
    for n in RERANKED_RECALL_KS:
        block[f"reranked_recall@{n}"] = float((ranked[:, :n] == truth[:, None]).any(axis=1).mean())
    return block


def registered_layer(table: pd.DataFrame) -> gpd.GeoDataFrame:
    """results.gpkg's `registered` layer: each query's final estimate as a point, with the
    source that gave it."""
    import geopandas as gpd

    from geotiles.index import CRS

    columns = ["query_id", "location_id", "source", "error_m", "top1_error_m", "tile_id",
               "inliers", "inlier_share", "heading_correction_deg", "scale",
               "altitude_estimate_m"]
    return gpd.GeoDataFrame(table[columns].reset_index(drop=True),
                            geometry=gpd.points_from_xy(table["lon"], table["lat"]), crs=CRS)


def register_evaluation(evaluation: Evaluation, index: Index, config: RegisterConfig, *,
                        north_up: bool, progress: bool) -> None:
    """Register every query against its top-k tiles: ``evaluation.registered`` and the
    ``registered`` block of its metrics (the retrieval metrics stay as they are)."""
    from ..position.map_targets import registration_targets
    from ..position.views import register_queries, uav_views

    depth = evaluation.metrics["ranking_depth"]
    gallery = evaluation.gallery
    row_of = pd.Series(np.arange(len(gallery)), index=gallery["tile_id"].to_numpy())
    # rankings.csv is query-major in the queries' order (g2cl.search.metrics.rankings_frame).
    ranked = row_of.loc[evaluation.rankings["tile_id"].to_numpy()].to_numpy().reshape(-1, depth)
    views = uav_views(index, evaluation.queries["query_id"])
    if not north_up:
        views["heading_deg"] = np.nan
    found = register_queries(views, registration_targets(index, gallery, config), ranked,
                             progress=progress)
    evaluation.registered = registered_table(evaluation.queries, gallery, ranked, found,
                                             max(config.k, *RERANKED_RECALL_KS))
    evaluation.metrics["registered"] = registered_metrics(evaluation.registered, k=config.k,
                                                          matcher=config.matcher,
                                                          against=config.against)
