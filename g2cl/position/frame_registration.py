"""Registering a flight's frames (``g2cl track --register``): each frame against its top-k
tiles, then what its registered neighbours can add. A registered frame's heading is carried to
the frames near it that did not register (:mod:`g2cl.position.flight_headings`), and so is its
position (:func:`carry_positions`)."""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from geotiles.geodesy import grid_spacing_m, haversine_m

from .flight_headings import (
    CARRY_ROUNDS,
    carried_headings,
    hypothesis_features,
    hypothesis_similarities,
    ranked_rows,
    subset,
)
from .heading import DEFAULT_SIGMA_DEG, HeadingPriors, wrap_deg
from .settings import REGISTERED_SIGMA_PX

if TYPE_CHECKING:
    from ..model.protocols import Embedder
    from ..search.map import SearchMap
    from .sequences import Sequence
    from .settings import TrackConfig
    from .views import TileCache


def fix_sigmas(sigma_m: float, gsd_m: np.ndarray) -> np.ndarray:
    """Each registered fix's sigma: ``sigma_m``, or REGISTERED_SIGMA_PX pixels of the map it
    was fitted on where that is more (a 5 m map window against a 0.5 m tile); NaN GSDs (no
    fix) give ``sigma_m``."""
    return np.fmax(sigma_m, REGISTERED_SIGMA_PX * np.asarray(gsd_m, np.float64))


def register_sequence(sequence: Sequence, search_map: SearchMap, tiles: TileCache,
                      features: np.ndarray, bias: np.ndarray, priors: HeadingPriors, *,
                      sigma_m: float, device: str = "cpu", progress: bool = False,
                      ranked: np.ndarray | None = None) -> tuple[np.ndarray, pd.DataFrame]:
    """Register each frame of ``sequence`` against its top-k tiles of ``search_map`` (exact
    search over the frame's heading hypotheses: ``features`` (F, R, D) and ``bias`` as
    :func:`g2cl.position.flight_headings.hypothesis_features` makes them; ``tiles`` a
    :class:`g2cl.position.views.TileCache`, whose config gives k). Each frame is turned by its
    prior's mean and its fit may turn it as far as ``priors`` allow.

    Returns (fixes (F, 3): lon, lat, ``sigma_m`` of the registered frames, NaN rows for the
    others; per frame ``registered``, ``registered_lon``/``_lat``, ``registered_inliers``,
    ``registered_inlier_share``, ``registered_tile_id``, ``registered_failure``,
    ``registered_heading_deg`` (the heading the fit measured) and ``registration_ms``, the
    registration's own time: view, features, match). ``ranked``: the gallery rows to register
    each frame against, instead of its top-k."""
    from .views import TIMING_COLUMNS, photo_views, register_queries, uav_views

    if sequence.source == "index":  # simulated frames: the index knows their GSD and tilt
        views = uav_views(search_map.index, sequence.frame_ids)
    else:
        views = photo_views(sequence.images, sequence.heading_deg)
    views["heading_deg"] = priors.turned_by()  # the prior, never the index's true heading
    if ranked is None:
        ranked = ranked_rows(features, bias, search_map, tiles.config.k, device)
    found = register_queries(views, tiles, ranked, priors=priors, depth=ranked.shape[1],
                             progress=progress)
    ok = found["registered"].to_numpy(bool)
    table = pd.DataFrame({
        "registered": ok,
        "registered_lon": found["lon"].to_numpy(np.float64),
        "registered_lat": found["lat"].to_numpy(np.float64),
        "registered_inliers": found["inliers"].to_numpy(),
        "registered_inlier_share": found["inlier_share"].to_numpy(np.float64),
        "registered_tile_id": np.where(ok, tiles.gallery["tile_id"].to_numpy()[
            found["tile_row"].to_numpy()], ""),
        "registered_failure": found["failure"].to_numpy(),
        "registered_heading_deg": found["corrected_heading_deg"].to_numpy(np.float64),
        "registration_ms": found[list(TIMING_COLUMNS)].sum(axis=1).to_numpy(),
    })
    sigma = fix_sigmas(sigma_m, found["gsd_m"].to_numpy(np.float64))
    fixes = np.full((len(table), 3), np.nan)
    fixes[ok] = np.column_stack([table["registered_lon"], table["registered_lat"], sigma])[ok]
    return fixes, table


def registered_frames(engine: Embedder, search_map: SearchMap, tiles: TileCache | None,
                      sequence: Sequence, features: np.ndarray, bias: np.ndarray,
                      priors: HeadingPriors, similarities: np.ndarray, sigma_m: float,
                      batch_size: int, progress: bool,
                      config: TrackConfig) -> tuple[np.ndarray | None, pd.DataFrame | None]:
    """(fixes, registration table) of a sequence: :func:`register_sequence` with the headings
    carried; the sequence's own fixes and None without registration (``tiles`` None)."""
    if tiles is None:
        return sequence.fixes, None
    fixes, registration = register_sequence(sequence, search_map, tiles, features, bias, priors,
                                            sigma_m=sigma_m, device=engine.device,
                                            progress=progress)
    if engine.card.north_up and not priors.as_is().all():
        _carry_headings(engine, search_map, tiles, sequence, priors, similarities, fixes,
                        registration, sigma_m, batch_size)
    carry_positions(search_map, tiles, sequence, features, bias, priors, fixes, registration,
                    sigma_m=sigma_m, max_speed_m_s=config.max_speed_m_s,
                    reach=config.carry_frames, device=engine.device)
    return fixes, registration


def carried_anchors(time_s: np.ndarray, registered: np.ndarray, tried: np.ndarray,
                    reach: int) -> np.ndarray:
    """Per frame, the registered frame whose position is carried to it (-1: none): for a
    frame that did not register and was not ``tried``, the registered frame nearest in time
    within ``reach`` frames (on a tie the earlier)."""
    anchors = np.flatnonzero(np.asarray(registered, bool))
    out = np.full(len(time_s), -1, np.int64)
    if not len(anchors):
        return out
    for frame in np.flatnonzero(~np.asarray(registered, bool) & ~np.asarray(tried, bool)):
        near = anchors[np.abs(anchors - frame) <= reach]
        if len(near):
            out[frame] = near[np.argmin(np.abs(time_s[near] - time_s[frame]))]
    return out


def carry_positions(search_map: SearchMap, tiles: TileCache, sequence: Sequence,
                    features: np.ndarray, bias: np.ndarray, priors: HeadingPriors,
                    fixes: np.ndarray, registration: pd.DataFrame, *, sigma_m: float,
                    max_speed_m_s: float, reach: int = 2, device: str = "cpu") -> None:
    """A registered frame's position carried to the frames near it that did not register
    (:func:`carried_anchors`, within ``reach`` frames; 0: none). Each is registered again
    against the k tiles nearest the registered position among those it can have reached: their
    centres lie within ``max_speed_m_s`` times the time between them, plus 3 sigma of the fix
    and one grid spacing, of that position. Where retrieval's top-k missed the frame's ground,
    the map around a neighbour's fix still holds it; the nearest tiles overlap the frame most
    (ranked by retrieval instead, an untrained encoder's best tile within reach often did not
    overlap it at all). Rounds go on while frames register (a frame registered so may carry
    further), each frame tried once; ``fixes`` and ``registration`` updated in place,
    ``position_carried`` marks the frames registered so."""
    registration["position_carried"] = False
    if len(search_map.tiles) < 2 or reach < 1:
        return
    lons, lats = search_map.tiles["lon"].to_numpy(), search_map.tiles["lat"].to_numpy()
    spacing = grid_spacing_m(lons, lats)
    tried = np.zeros(len(registration), bool)
    time_s = np.asarray(sequence.time_s, np.float64)
    for _ in range(CARRY_ROUNDS):
        anchor = carried_anchors(time_s, registration["registered"].to_numpy(bool), tried, reach)
        rows = np.flatnonzero(anchor >= 0)
        if not len(rows):
            return
        tried[rows] = True
        ranked = np.full((len(rows), tiles.config.k), -1, np.int64)
        for i, (row, a) in enumerate(zip(rows, anchor[rows])):
            radius = max_speed_m_s * abs(time_s[row] - time_s[a]) + 3 * fixes[a, 2] + spacing
            inside = search_map.within_radius(tuple(fixes[a, :2]), radius)
            apart = haversine_m(lons[inside], lats[inside], fixes[a, 0], fixes[a, 1])
            chosen = inside[np.argsort(apart, kind="stable")][: tiles.config.k]
            ranked[i, : len(chosen)] = chosen
        has = (ranked >= 0).any(axis=1)
        some = rows[has]
        if not len(some):  # no frame registers: the next round would find no new anchor
            return
        subset_priors = dataclasses.replace(priors, mean_deg=priors.mean_deg[some],
                                            sigma_deg=priors.sigma_deg[some])
        new_fixes, table = register_sequence(
            subset(sequence, some, np.asarray(sequence.heading_deg, np.float64)[some]), search_map,
            tiles, features[some], bias[some], subset_priors, sigma_m=sigma_m, device=device,
            ranked=ranked[has])
        won = table["registered"].to_numpy(bool)
        table.index = registration.index[some]
        table = table[won]
        registration.loc[table.index, table.columns] = table
        registration.loc[table.index, "position_carried"] = True
        fixes[some[won]] = new_fixes[won]


def _carry_headings(engine, search_map, tiles, sequence, priors, similarities, fixes,
                    registration, sigma_m, batch_size) -> None:
    """The registered heading carried forward (:mod:`g2cl.position.flight_headings`): frames
    that did not register, near one that did, embedded and registered again at the heading it
    measured; ``similarities``, ``fixes`` and ``registration`` updated in place."""
    tried = np.full(len(registration), np.nan)
    registration["heading_carried"] = False
    idle = 0
    for round_number in range(CARRY_ROUNDS):  # a frame registered by the carry may carry further
        carried = carried_headings(priors.turned_by(), registration["registered_heading_deg"],
                                   registration["registered"], flips=priors.flips,
                                   later=bool(round_number % 2))  # ties: each side in turn
        fresh = np.isfinite(carried) & ~(np.abs(wrap_deg(carried - tried)) < 1.0)
        rows = np.flatnonzero(fresh)
        idle = idle + 1 if not len(rows) else 0
        if idle == 2:  # neither side has a heading left to try
            return
        if not len(rows):
            continue
        tried[rows] = carried[rows]
        registration.loc[registration.index[rows], "heading_carried"] = True
        _register_again(engine, search_map, tiles, sequence, priors, rows, carried[rows],
                        similarities, fixes, registration, sigma_m, batch_size)


def _register_again(engine, search_map, tiles, sequence, priors, rows, headings, similarities,
                    fixes, registration, sigma_m, batch_size) -> None:
    """Frames ``rows`` embedded and registered again around ``headings``, in place."""
    sigma = priors.sigma_deg[rows]
    # A frame without a prior gets the default one around the heading carried to it.
    again = HeadingPriors.known(headings, np.where(sigma > 0, sigma, DEFAULT_SIGMA_DEG),
                                flips=priors.flips, turns=priors.turns)
    features, bias = hypothesis_features(engine, [sequence.images[r] for r in rows], again,
                                         batch_size=batch_size, progress=False)
    similarities[rows] = hypothesis_similarities(features, bias, search_map)[1]
    new_fixes, table = register_sequence(subset(sequence, rows, headings), search_map, tiles,
                                         features, bias, again, sigma_m=sigma_m,
                                         device=engine.device)
    table.index = registration.index[rows]
    registration.loc[table.index, table.columns] = table
    fixes[rows] = new_fixes
