"""Flights in an evaluation: the index's simulated flights, tracked on the evaluation's embeddings.

`g2cl evaluate` ranks single views (:func:`g2cl.queries.query_views` leaves flight frames
out). When the index also holds flights (`geotiles fly`) whose every frame lies at a location of
the query split (every flight when the index has no split), each is filtered and smoothed over
the gallery's locations by :mod:`g2cl.track`, as `g2cl track` does by default: no start prior,
retrieval only (registration is not used for flights), the training temperature. The frames are
embedded by the same encoder as the queries and matched against the same gallery embeddings.

The evaluation then gains ``flights.csv`` (one row per frame: the :func:`g2cl.track.sequence_table`
columns, the truth and each estimate's error) and the ``flights`` block of metrics.json:
:func:`g2cl.track.flight_metrics` per flight and estimate (raw, filtered, smoothed), and ``all``,
the same pooled over the flights' frames, both rebuilt from flights.csv alone by
:func:`recompute_flights`. Flights that leave the query split are named in ``left_out``.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import pandas as pd

from geotiles.errors import InputError
from geotiles.geodesy import haversine_m
from geotiles.index import Index, index_path

from .sequences import Sequence, index_sequences
from .track import (
    WITHIN_M,
    StateGrid,
    TrackConfig,
    flight_metrics,
    location_similarities,
    retrieval_likelihood,
    sequence_table,
    track,
)

FLIGHTS_FILE = "flights.csv"
ESTIMATES = ("raw", "filtered", "smoothed")
AFTER_FRAMES = 5  # the "no frame beyond 20 m after the 5th"
NEAR_M = 10.0
WORST_KEY = f"worst_after_{AFTER_FRAMES}_m"
TIME_KEY = f"time_to_{NEAR_M:g}m_s"  # the keys g2cl.track.flight_metrics writes
STAGE = "retrieval (registration not used)"


def flights_of_split(index: Index, split: str | None) -> tuple[list[Sequence], list[str]]:
    """(the flights whose every frame lies at a location of ``split``, the ids of those that
    leave it); with ``split`` None (an index without a split) every flight is kept."""
    frames = index.uav()
    frames = frames[frames["sequence_id"] != ""]
    if frames.empty:
        return [], []
    if split is None:
        return index_sequences(index), []
    in_split = set(index.locations.loc[index.locations["split"] == split, "location_id"])
    inside = frames.groupby("sequence_id")["location_id"].agg(lambda ids: set(ids) <= in_split)
    kept = sorted(inside.index[inside.to_numpy(bool)])
    left_out = sorted(inside.index[~inside.to_numpy(bool)])
    return (index_sequences(index, kept) if kept else []), left_out


def _numpy(features) -> np.ndarray:
    """Features as a float32 array, from a (possibly GPU) tensor or an array."""
    if hasattr(features, "detach"):
        features = features.detach().cpu().numpy()
    return np.asarray(features, dtype=np.float32)


def track_flights(sequences, frame_features, gallery: pd.DataFrame, gallery_features,
                  index: Index, config: TrackConfig) -> pd.DataFrame:
    """One row per frame of every flight, filtered and smoothed over the gallery's locations.

    ``frame_features``: one (F, D) array per sequence, L2-normalised like ``gallery_features``
    (rows in ``gallery``'s order); the state grid is the gallery's distinct locations at their
    centres in ``index``, one grid for all flights, as :func:`g2cl.track.track_sequences` makes it.
    """
    gallery_features = _numpy(gallery_features)
    centres = index.locations.set_index("location_id")
    if gallery["location_id"].nunique() < 2:
        raise InputError(index_path(index.root), "tracking flights needs a gallery of at least "
                                                 "two locations")
    grid, tables = None, []
    for sequence, features in zip(sequences, frame_features):
        ids, similarities = location_similarities(_numpy(features), gallery_features,
                                                  gallery["location_id"])
        if grid is None:
            grid = StateGrid(centres.loc[ids, "lon"].to_numpy(), centres.loc[ids, "lat"].to_numpy())
        likelihoods = retrieval_likelihood(similarities, config.temperature, config.floor)
        result = track(grid, likelihoods, sequence.time_s, config,
                       raw=similarities.argmax(axis=1))
        table = sequence_table(grid, result, sequence.time_s)
        table.insert(0, "sequence_id", sequence.sequence_id)
        table.insert(1, "frame", np.arange(len(table)))
        table.insert(2, "frame_id", sequence.frame_ids)
        table["raw_location_id"] = ids[result.raw]
        table["true_lon"], table["true_lat"] = sequence.true_lonlat.T
        for name in ESTIMATES:
            table[f"{name}_error_m"] = _errors(table, name)
        tables.append(table)
    return pd.concat(tables, ignore_index=True)


def _errors(frames: pd.DataFrame, name: str) -> np.ndarray:
    return haversine_m(frames[f"{name}_lon"].to_numpy(np.float64),
                       frames[f"{name}_lat"].to_numpy(np.float64),
                       frames["true_lon"].to_numpy(np.float64),
                       frames["true_lat"].to_numpy(np.float64))


def flights_metrics(frames: pd.DataFrame) -> dict:
    """``sequences``: :func:`g2cl.track.flight_metrics` of each flight; ``all``: per estimate,
    mean, median and max error and the shares within 5, 10 and 20 m over every frame of every
    flight, the worst error after the first 5 frames of any flight, the slowest flight's time to
    its first frame within 10 m (None when some flight never comes that close) and how many
    flights do. Errors come from the lon/lat columns, not the written ``*_error_m`` ones."""
    sequences = {
        sequence_id: flight_metrics(rows.sort_values("frame").reset_index(drop=True),
                                    after_frames=AFTER_FRAMES, near_m=NEAR_M)
        for sequence_id, rows in frames.groupby("sequence_id", sort=True)
    }
    pooled = {}
    for name in ESTIMATES:
        errors = _errors(frames, name)
        per_flight = [metrics[name] for metrics in sequences.values()]
        worst = [m[WORST_KEY] for m in per_flight if m[WORST_KEY] is not None]
        times = [m[TIME_KEY] for m in per_flight]
        pooled[name] = {
            "mean_m": float(errors.mean()),
            "median_m": float(np.median(errors)),
            "max_m": float(errors.max()),
            **{f"within_{m}m": float(np.mean(errors <= m)) for m in WITHIN_M},
            WORST_KEY: max(worst) if worst else None,
            TIME_KEY: None if None in times else max(times),
            f"flights_within_{NEAR_M:g}m": sum(t is not None for t in times),
        }
    return {"sequences": sequences, "all": pooled}


def flights_block(frames: pd.DataFrame, config: TrackConfig, left_out: list[str]) -> dict:
    """metrics.json's ``flights`` block (module notes)."""
    return {
        "flights": int(frames["sequence_id"].nunique()),
        "frames": len(frames),
        "rejected": int(frames["rejected"].sum()),
        "left_out": left_out,
        "stage": STAGE,
        "start": None,
        "settings": dataclasses.asdict(config),
        "definition": f"per-frame haversine error of each estimate against the simulator's "
                      f"true position; worst after the first {AFTER_FRAMES} frames; time from "
                      f"the first frame to the first within {NEAR_M:g} m",
        **flights_metrics(frames),
    }


def recompute_flights(eval_dir: str | os.PathLike) -> dict:
    """The ``sequences`` and ``all`` metrics of an evaluation's flights from flights.csv alone."""
    path = Path(eval_dir) / FLIGHTS_FILE
    if not path.is_file():
        raise InputError(path, "missing from the evaluation directory")
    frames = pd.read_csv(path, dtype={"sequence_id": str, "frame_id": str,
                                      "raw_location_id": str}, keep_default_na=False)
    return flights_metrics(frames)
