"""What each tracked frame's position rests on, and "none" where nothing supports it.

A frame's estimate (filtered or smoothed) is a fix of stage:

- ``registered`` (or ``given fix``): a position fix entered the filter at this frame, and the
  estimate sits on it (the filter's ``on_fix``: its most probable location agrees with the fix);
- ``retrieval``: the frame's own retrieval is confident by the calibrated rule
  (:mod:`g2cl.search.calibration`; without a calibration no retrieval is) and the estimate lies
  within :data:`FILTER_RADIUS_M` of the retrieved location (a smoother may move it away);
- ``filter``: the filter's posterior is concentrated: at least :data:`FILTER_CONFIDENT` of its
  mass lies within :data:`FILTER_RADIUS_M` of the estimate (``filtered_p20m``,
  ``smoothed_p20m``: :func:`mass_within`);
- ``none``: none of these. The estimate stays in the outputs as the filter's prediction, marked
  ``none``: no fix.

:data:`FILTER_CONFIDENT` was set before any benchmark, and looked at on the shipped sample's
lawnmower flights: retrieval alone, the smoothed posterior mass within 20 m stayed below 0.7
there (every frame within 20 m of the truth, or not, was "none" by it), so the ``filter``
stage is left to posteriors that fixes have pinned, and to frames between them.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from ..search.calibration import CONFIDENT_RULE, Calibration
from ..search.positions import CONFIDENCE_K, location_confidence, position_errors
from .hmm import StateGrid

FILTER_CONFIDENT = 0.95
FILTER_RADIUS_M = 20.0
FIX_STAGES = ("registered", "given fix", "retrieval", "filter", "none")
BEYOND_M = 20.0


def retrieval_confidence(ids: np.ndarray, similarities: np.ndarray, *, temperature: float,
                         k: int = CONFIDENCE_K) -> np.ndarray:
    """Each frame's retrieval confidence from its (F, N) similarities to the N locations
    ``ids``: :func:`g2cl.search.positions.location_confidence` of its best ``k``, as localise
    computes it."""
    order = np.argsort(-similarities, axis=1, kind="stable")[:, :k]
    scores = np.take_along_axis(similarities, order, axis=1)
    return location_confidence(np.asarray(ids)[order], scores, temperature=temperature, k=k)


def mass_within(grid: StateGrid, marginals: np.ndarray, estimates: np.ndarray,
                radius_m: float = FILTER_RADIUS_M) -> np.ndarray:
    """(F,) posterior mass of each frame's marginal (F, N) within ``radius_m`` of its (F, 2)
    lon/lat estimate, over the states of ``grid`` (a :class:`g2cl.position.hmm.StateGrid`)."""
    return np.array([marginal[grid.within(lon, lat, radius_m)].sum()
                     for marginal, (lon, lat) in zip(marginals, estimates)])


def frame_stages(source: np.ndarray, on_fix: np.ndarray, confident: np.ndarray,
                 posterior_confidence: np.ndarray) -> np.ndarray:
    """The stage of each frame's estimate (module notes); ``source``: what each frame's fix was
    (``registered`` or ``given fix``) where the estimate sits on one (``on_fix``)."""
    return np.where(np.asarray(on_fix, bool), np.asarray(source, dtype=object),
                    np.where(np.asarray(confident, bool), "retrieval",
                             np.where(np.asarray(posterior_confidence) >= FILTER_CONFIDENT,
                                      "filter", "none")))


def stages_block(frames: pd.DataFrame, calibration: Calibration | None) -> dict:
    """metrics.json's ``stages``: the rule, and :func:`stage_metrics` per sequence and
    estimate."""
    fitted = (f"fitted on {calibration.fitted_on}" if calibration is not None else
              "no calibration given: none is")
    return {
        "rule": (f"registered or given fix: the estimate sits on a fix the filter used; "
                 f"retrieval: {CONFIDENT_RULE} ({fitted}), the estimate within "
                 f"{FILTER_RADIUS_M:g} m of the retrieved location; filter: posterior mass within "
                 f"{FILTER_RADIUS_M:g} m >= {FILTER_CONFIDENT}; else none"),
        **{sequence_id: {estimate: stage_metrics(rows, estimate)
                         for estimate in ("filtered", "smoothed")}
           for sequence_id, rows in frames.groupby("sequence_id", sort=False)},
    }


def stage_metrics(table: pd.DataFrame, estimate: str) -> dict:
    """Per stage of ``estimate`` (``filtered`` or ``smoothed``) of one sequence: its frames; with
    the truth, the fixes (every stage but ``none``) 20 m or more off and the frames of ``none``
    within 20 m; with frames over a map hole (``off_map``), :func:`hole_metrics`."""
    stages = table[f"{estimate}_stage"].to_numpy()
    out = {"frames_by_stage": {s: int((stages == s).sum()) for s in FIX_STAGES
                               if (stages == s).any()}}
    true = table[["true_lon", "true_lat"]].to_numpy(np.float64)
    if not np.isfinite(true).all():
        return out
    errors = position_errors(table[[f"{estimate}_lon", f"{estimate}_lat"]].to_numpy(np.float64),
                             true)
    fixed = stages != "none"
    out[f"fixes_beyond_{BEYOND_M:g}m"] = int((fixed & ~(errors < BEYOND_M)).sum())
    out[f"none_within_{BEYOND_M:g}m"] = int((~fixed & (errors < BEYOND_M)).sum())
    if "off_map" in table and table["off_map"].fillna(False).astype(bool).any():
        out.update(hole_metrics(table["off_map"].fillna(False).to_numpy(bool), fixed, errors))
    return out


def hole_metrics(off_map: np.ndarray, fixed: np.ndarray, errors: np.ndarray) -> dict:
    """Frames over map holes: how many, how many of them were reported as fixes 20 m or more
    off, and per hole the frames after it until the first estimate within 20 m before the next
    hole (1: the first frame after the hole; None: none), with the slowest recovery; a hole
    that ends the flight has no recovery."""
    edges = np.diff(np.concatenate([[0], off_map.astype(int), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)  # ends: exclusive
    recoveries = []
    for end in ends[ends < len(off_map)]:
        later = starts[starts > end]
        back = np.flatnonzero(errors[end:later[0] if len(later) else len(errors)] < BEYOND_M)
        recoveries.append(int(back[0]) + 1 if len(back) else None)
    known = [r for r in recoveries if r is not None]
    return {
        "off_map_frames": int(off_map.sum()), "holes": len(starts),
        f"off_map_fixes_beyond_{BEYOND_M:g}m": int((off_map & fixed & ~(errors < BEYOND_M)).sum()),
        "recovery_frames": recoveries,
        "slowest_recovery_frames": (None if None in recoveries or not recoveries
                                    else max(known)),
    }
