"""Tracking flights: each frame retrieved (and registered), then filtered and smoothed over the
map's locations by the HMM of :mod:`g2cl.position.hmm`; per-sequence errors where the truth is known."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Collection
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from ..search.map import SearchMap
from ..search.positions import WITHIN_RULE, error_summary, position_errors
from .emission import retrieval_likelihood
from .flight_headings import PriorSettings, hypothesis_features, hypothesis_similarities
from .frame_registration import registered_frames
from .hmm import StateGrid, TrackResult, start_prior, track
from .sequences import Sequence
from .settings import REGISTERED_SIGMA_M, TrackConfig
from .track_stages import (
    FILTER_RADIUS_M,
    frame_stages,
    mass_within,
    retrieval_confidence,
    stages_block,
)
from .unmapped import with_unmapped

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

    from ..model.protocols import Embedder
    from ..search.calibration import Calibration
    from .settings import RegisterConfig
    from .views import TileCache

ESTIMATES = ("raw", "filtered", "smoothed")
AFTER_FRAMES = 5  # "no frame beyond 20 m after the 5th"
NEAR_M = 10.0



def sequence_table(grid: StateGrid, result: TrackResult, time_s: ArrayLike) -> pd.DataFrame:
    """One row per frame: raw, filtered and smoothed lon/lat, confidences, whether the raw fix
    was rejected, whether a position fix entered the filter (``fix_used``) and whether each
    estimate is fix-weighted (``filtered_on_fix``, ``smoothed_on_fix``)."""
    table = pd.DataFrame({"time_s": np.asarray(time_s, dtype=np.float64)})
    table["raw_lon"], table["raw_lat"] = grid.lon[result.raw], grid.lat[result.raw]
    for name in ("filtered", "smoothed"):
        table[f"{name}_lon"], table[f"{name}_lat"] = getattr(result, name).T
    table["filtered_confidence"] = result.filtered_confidence
    table["smoothed_confidence"] = result.smoothed_confidence
    table["rejected"] = result.rejected
    table["fix_used"] = result.fix_used
    table["filtered_on_fix"] = result.filtered_on_fix
    table["smoothed_on_fix"] = result.smoothed_on_fix
    return table


def flight_metrics(table: pd.DataFrame, *, after_frames: int = AFTER_FRAMES,
                   near_m: float = NEAR_M) -> dict[str, dict[str, float | None]]:
    """Errors of one sequence against its truth (``true_lon``/``true_lat``), for each estimate.

    Per estimate: :func:`g2cl.search.positions.error_summary` of the per-frame errors, the
    worst error after the first ``after_frames`` frames, and the time from the first frame to
    the first frame within ``near_m`` (None when none is).
    """
    true = table[["true_lon", "true_lat"]].to_numpy(np.float64)
    metrics = {}
    for name in ESTIMATES:
        errors = position_errors(table[[f"{name}_lon", f"{name}_lat"]].to_numpy(np.float64), true)
        near = np.flatnonzero(errors < near_m)
        later = errors[after_frames:]
        metrics[name] = {
            **error_summary(errors),
            f"worst_after_{after_frames}_m": float(later.max()) if len(later) else None,
            f"time_to_{near_m:g}m_s": (float(table["time_s"].iloc[near[0]] - table["time_s"].iloc[0])
                                       if len(near) else None),
        }
    return metrics


# What a frame without a heading lacks, by where its sequence comes from (Sequence.source).
_NO_HEADING = {"photos": "no DJI XMP yaw", "csv": "an empty heading_deg in the frames CSV",
               "index": "no heading_deg in the index"}


def check_headings(sequences: Collection[Sequence], *, north_up: bool,
                   unrotated: bool = False) -> None:
    """For a model trained north-up, every frame needs a heading to be turned north-up by, as
    localise's photos do (:func:`g2cl.position.photos.query_headings`): the first frame
    without one is an InputError naming its image, unless ``unrotated`` says such frames are
    north-up already (they are then used as they are)."""
    from .photos import refuse_missing_headings

    if not north_up:
        return
    for sequence in sequences:
        refuse_missing_headings(sequence.images, sequence.heading_deg, unrotated=unrotated,
                                why=_NO_HEADING.get(sequence.source, "no heading"),
                                given="a heading_deg per frame (Sequence.heading_deg)")


def track_sequences(engine: Embedder, search_map: SearchMap, sequences: Collection[Sequence],
                    config: TrackConfig | None = None, *, start: tuple[float, float] | None = None,
                    register: RegisterConfig | None = None,
                    register_sigma_m: float = REGISTERED_SIGMA_M, batch_size: int = 64,
                    unrotated: bool = False, prior: PriorSettings = PriorSettings(),
                    calibration: Calibration | None = None,
                    progress: bool = False) -> tuple[pd.DataFrame, dict]:
    """Retrieve every frame of ``sequences`` (:mod:`g2cl.position.sequences`), embedded by
    ``engine``, against the tiles of ``search_map``, then filter and smooth each sequence over
    the map's locations and its unmapped ground (:mod:`g2cl.position.unmapped`).

    ``config``: the filter's settings (a temperature of None is the model's). ``start``:
    (lon, lat) of the first frame of every sequence, else no prior.
    ``register``: a :class:`g2cl.position.register.RegisterConfig` to register every frame
    against its top-k tiles and feed the registered positions to the filter as fixes of
    ``register_sigma_m`` (:func:`register_sequence`; the map needs its index), else the
    sequence's own ``fixes``, if any. A north-up model needs every frame's heading
    (:func:`check_headings`), unless ``unrotated`` says the frames without one are north-up
    already or ``prior`` (:class:`g2cl.position.flight_headings.PriorSettings`) says there is
    no heading prior at all. Each frame is retrieved over its prior's heading hypotheses, and
    with ``register`` a registered frame's heading is carried to its neighbours
    (:mod:`g2cl.position.flight_headings`). ``calibration``: which retrievals are confident.

    Returns (frames, metrics): per frame ``sequence_id``, ``frame``, ``frame_id``, ``image``, the
    :func:`sequence_table` columns, ``source``, ``true_lon``/``true_lat`` (NaN without truth),
    the stages' (:mod:`g2cl.position.track_stages`) and with ``register`` the registration's
    columns; the content of ``g2cl track``'s metrics.json (:func:`track_metrics`).
    """
    search_map.check_engine(engine)
    if not prior.unknown:
        check_headings(sequences, north_up=engine.card.north_up, unrotated=unrotated)
    config = (config or TrackConfig()).for_model(engine.card)
    tiles = _tile_cache(search_map, register)
    tables, grid = [], None
    for sequence in sequences:
        priors = prior.priors(sequence.heading_deg, north_up=engine.card.north_up)
        features, bias = hypothesis_features(engine, sequence.images, priors,
                                             batch_size=batch_size, progress=progress)
        ids, similarities = hypothesis_similarities(features, bias, search_map)
        if grid is None:  # one grid for all sequences: its transition kernels are shared
            centres = search_map.state_centres(ids)
            grid = StateGrid.over_map(centres[:, 0], centres[:, 1], config.unmapped_margin)
        fixes, registration = registered_frames(engine, search_map, tiles, sequence, features, bias,
                                                priors, similarities, register_sigma_m, batch_size,
                                                progress, config)
        emission = with_unmapped(retrieval_likelihood(similarities, config.temperature,
                                                      config.floor), len(grid) - grid.mapped)
        result = track(grid, emission, sequence.time_s, config,
                       prior=None if start is None else start_prior(grid, *start, config),
                       raw=similarities.argmax(axis=1), fixes=fixes)
        table = _frames_table(sequence, grid, result, ids, registration,
                              "registered" if tiles is not None else "given fix")
        _stage_columns(table, grid, result, ids, similarities, engine.card.temperature,
                       calibration)
        tables.append(table)
    frames = pd.concat(tables, ignore_index=True)
    metrics = track_metrics(frames, sequences, config, engine, search_map, start=start,
                            register=register, register_sigma_m=register_sigma_m, prior=prior)
    metrics["stages"] = stages_block(frames, calibration)
    return frames, metrics


def _stage_columns(table: pd.DataFrame, grid: StateGrid, result: TrackResult, ids,
                   similarities, temperature: float, calibration: Calibration | None) -> None:
    """The retrieval's confidence, the posterior mass near each estimate and each estimate's
    stage (:mod:`.track_stages`), in place."""
    table["filtered_p20m"] = mass_within(grid, result.alphas, result.filtered)
    table["smoothed_p20m"] = mass_within(grid, result.gammas, result.smoothed)
    confidence = retrieval_confidence(ids, similarities, temperature=temperature)
    table["retrieval_confidence"] = confidence
    table["confident"] = (calibration.confident(confidence) if calibration is not None
                          else np.zeros(len(table), bool))
    raw = table[["raw_lon", "raw_lat"]].to_numpy(np.float64)
    for estimate in ("filtered", "smoothed"):
        # A confident retrieval supports the estimate only where the estimate is at it.
        at_raw = position_errors(table[[f"{estimate}_lon", f"{estimate}_lat"]].to_numpy(
            np.float64), raw) < FILTER_RADIUS_M
        table[f"{estimate}_stage"] = frame_stages(
            table["source"].to_numpy(), table[f"{estimate}_on_fix"].to_numpy(bool),
            table["confident"].to_numpy(bool) & at_raw, table[f"{estimate}_p20m"].to_numpy())


def _tile_cache(search_map: SearchMap, register: RegisterConfig | None) -> TileCache | None:
    """The tiles registration matches (None without registration)."""
    if register is None:
        return None
    from .map_targets import registration_targets

    return registration_targets(search_map.index, search_map.tiles, register,
                                where=search_map.where, meta=None if search_map.gallery is None
                                else search_map.gallery.meta)


def _frames_table(sequence: Sequence, grid: StateGrid, result, ids: np.ndarray, registration,
                  fix_source: str) -> pd.DataFrame:
    """One sequence's rows of the frames table (:func:`track_sequences`)."""
    table = sequence_table(grid, result, sequence.time_s)
    table.insert(0, "sequence_id", sequence.sequence_id)
    table.insert(1, "frame", np.arange(len(table)))
    table.insert(2, "frame_id", sequence.frame_ids)
    table.insert(3, "image", [os.fspath(p) for p in sequence.images])
    table.insert(5, "time", sequence.clock_times())
    table["source"] = np.where(result.fix_used, fix_source, "retrieval")
    table["raw_location_id"] = ids[result.raw]
    table["heading_deg"], table["altitude_m"] = sequence.heading_deg, sequence.altitude_m
    table["true_lon"], table["true_lat"] = sequence.true_lonlat.T
    if sequence.off_map is not None:
        table["off_map"] = sequence.off_map
    if registration is not None:
        table = pd.concat([table, registration], axis=1)
        table["fix_rejected"] = table["registered"] & ~table["fix_used"]
    return table


def track_metrics(frames: pd.DataFrame, sequences: Collection[Sequence], config: TrackConfig,
                  engine: Embedder, search_map: SearchMap, *,
                  start: tuple[float, float] | None = None,
                  register: RegisterConfig | None = None,
                  register_sigma_m: float = REGISTERED_SIGMA_M,
                  prior: PriorSettings = PriorSettings()) -> dict:
    """The content of ``g2cl track``'s metrics.json: :func:`flight_metrics` per sequence with
    truth, the frames and rejected raw fixes, the filter's settings, the start prior, the stage
    and (with ``register``) :func:`registration_summary`, and what the track was made from."""
    with_truth = {s.sequence_id for s in sequences if s.has_truth()}
    per_sequence = {sequence_id: flight_metrics(rows.reset_index(drop=True))
                    for sequence_id, rows in frames.groupby("sequence_id", sort=False)
                    if sequence_id in with_truth}
    gallery = search_map.gallery
    return {
        "sequences": per_sequence,
        "frames": len(frames),
        "rejected": int(frames["rejected"].sum()),
        "settings": dataclasses.asdict(config),
        "start": None if start is None else list(start),
        "stage": ("retrieval (registration not used)" if register is None else
                  "retrieval + registered fixes"),
        "registration": None if register is None else registration_summary(
            frames, register, register_sigma_m),
        "heading_prior": dataclasses.asdict(prior),
        "within_rule": WITHIN_RULE,
        "model": None if engine.source is None else os.fspath(engine.source),
        "engine": engine.kind,
        "index": None if search_map.index is None else os.fspath(search_map.index.root),
        "gallery": None if gallery is None else os.fspath(gallery.folder),
    }


def registration_summary(frames: pd.DataFrame, config: RegisterConfig, sigma_m: float) -> dict:
    """The `registration` block of a registered track: how many frames registered, how many of
    those fixes the filter used or rejected, and the registration's time."""
    return {
        "matcher": config.matcher,
        "registered_on": config.against,
        "k": config.k,
        "sigma_m": sigma_m,
        "frames_registered": int(frames["registered"].sum()),
        "registration_rate": float(frames["registered"].mean()),
        "fixes_used": int(frames["fix_used"].sum()),
        "fixes_rejected": int(frames["fix_rejected"].sum()),
        "median_ms_per_frame": float(frames["registration_ms"].median()),
    }
