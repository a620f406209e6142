"""All metrics of an evaluation, with the per-altitude and per-scale breakdowns."""

from __future__ import annotations

from dataclasses import dataclass, field

import geopandas as gpd
import numpy as np
import pandas as pd

from ..search.calibration import Calibration
from ..search.metrics import metrics_from_rankings

RANKING_DEPTH = 100
REFINE_K = 5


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
    calibration: Calibration | None = None  # calibration.json, when there were views to fit on


def scale_key(scale: float) -> str:
    return str(int(scale))


def altitude_key(altitude_m: float) -> str:
    return "unknown" if not np.isfinite(altitude_m) else str(int(round(altitude_m)))


def _numeric_first(key: str):
    return (0, int(key)) if key != "unknown" else (1, 0)


def summarise(rankings: pd.DataFrame, queries: pd.DataFrame, gallery: pd.DataFrame,
              locations: pd.DataFrame, scale_rankings: dict[str, pd.DataFrame], *,
              refine_k: int = REFINE_K, refine_temperature: float | None = None) -> dict:
    """All metrics, with the per-altitude and per-scale breakdowns, from the written tables.

    The one function that both :func:`evaluate_features` and :func:`recompute_metrics` call,
    so the file and the recomputation cannot drift apart; each part is
    :func:`g2cl.search.metrics.metrics_from_rankings` on a subset of the tables.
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
    if "off_map" in queries.columns and queries["off_map"].astype(bool).any():
        # Views of ground the map does not cover (geotiles.photos' off_map) apart from the rest.
        off_map = queries["off_map"].astype(bool)
        metrics["by_coverage"] = {
            key: compute(rankings[rankings["query_id"].isin(rows["query_id"])], rows, gallery, "ap")
            for key, rows in (("on_map", queries[~off_map]), ("off_map", queries[off_map]))
            if len(rows)
        }
    gallery_scales = gallery["scale"].map(lambda s: "" if pd.isna(s) else scale_key(s))
    metrics["by_scale"] = {
        key: compute(scale_rankings[key], queries, gallery[gallery_scales == key],
                     f"ap_scale_{key}")
        for key in sorted(scale_rankings, key=int)
    }
    return metrics
