"""Flights in an evaluation: the index's simulated flights, tracked over the evaluation's map.

`g2cl evaluate` ranks single views (:func:`g2cl.search.queries.query_views` leaves flight frames
out). When the index also holds flights (`geotiles fly`) whose every frame lies at a location of
the query split (every flight when the index has no split), each is filtered and smoothed over
the gallery's locations by :func:`g2cl.position.track.track_sequences`, as `g2cl track` does by
default: no start prior, retrieval only (registration is not used for flights), the training
temperature. The frames are embedded by the same engine as the queries and matched against the
same gallery embeddings.

The evaluation then gains ``flights.csv`` (one row per frame: the frames table of
:func:`g2cl.position.track.track_sequences` and each estimate's error) and the ``flights`` block
of metrics.json: :func:`g2cl.position.track.flight_metrics` per flight and estimate (raw,
filtered, smoothed), and ``all``, the same pooled over the flights' frames, both rebuilt from
flights.csv alone by :func:`recompute_flights`. Flights that leave the query split are named in
``left_out``.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Collection
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from geotiles.errors import InputError
from geotiles.index import Index

from ..position.sequences import Sequence, index_sequences
from ..position.settings import TrackConfig
from ..position.track import (
    AFTER_FRAMES,
    ESTIMATES,
    NEAR_M,
    flight_metrics,
    track_sequences,
)
from ..search.map import SearchMap
from ..search.positions import WITHIN_RULE, error_summary, position_errors

if TYPE_CHECKING:
    from ..model.protocols import Embedder
    from ..search.calibration import Calibration

FLIGHTS_FILE = "flights.csv"
WORST_KEY = f"worst_after_{AFTER_FRAMES}_m"
TIME_KEY = f"time_to_{NEAR_M:g}m_s"  # the keys g2cl.position.track.flight_metrics writes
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


def track_flights(engine: Embedder, search_map: SearchMap, sequences: Collection[Sequence],
                  config: TrackConfig, *, calibration: Calibration | None = None,
                  batch_size: int = 64, progress: bool = False) -> pd.DataFrame:
    """flights.csv: one row per frame of every flight, tracked over ``search_map``
    (:func:`g2cl.position.track.track_sequences`, its stages by ``calibration``), with each
    estimate's error."""
    frames, _ = track_sequences(engine, search_map, sequences, config, batch_size=batch_size,
                                calibration=calibration, progress=progress)
    for name in ESTIMATES:
        frames[f"{name}_error_m"] = _errors(frames, name)
    return frames


def _errors(frames: pd.DataFrame, name: str) -> np.ndarray:
    return position_errors(frames[[f"{name}_lon", f"{name}_lat"]].to_numpy(np.float64),
                           frames[["true_lon", "true_lat"]].to_numpy(np.float64))


def flights_metrics(frames: pd.DataFrame) -> dict:
    """``sequences``: :func:`g2cl.position.track.flight_metrics` of each flight; ``all``: per
    estimate, :func:`g2cl.search.positions.error_summary` over every frame of every flight, the
    worst error after the first frames of any flight, the slowest flight's time to its first
    frame within 10 m (None when some flight never comes that close) and how many flights do.
    Errors come from the lon/lat columns, not the written ``*_error_m`` ones."""
    sequences = {
        sequence_id: flight_metrics(rows.sort_values("frame").reset_index(drop=True))
        for sequence_id, rows in frames.groupby("sequence_id", sort=True)
    }
    pooled = {}
    for name in ESTIMATES:
        per_flight = [metrics[name] for metrics in sequences.values()]
        worst = [m[WORST_KEY] for m in per_flight if m[WORST_KEY] is not None]
        times = [m[TIME_KEY] for m in per_flight]
        pooled[name] = {
            **error_summary(_errors(frames, name)),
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
                      f"the first frame to the first within {NEAR_M:g} m; {WITHIN_RULE}",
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
