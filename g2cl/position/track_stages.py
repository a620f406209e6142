"""What each tracked frame's position rests on, and "none" where nothing supports it.

A frame's estimate (filtered or smoothed) is a fix of stage:

- ``registered`` (or ``given fix``): a position fix entered the filter at this frame and the
  filter used it;
- ``retrieval``: the frame's own retrieval is confident by the calibrated rule
  (:mod:`g2cl.search.calibration`; without a calibration no retrieval is);
- ``filter``: the filter's posterior is concentrated: at least :data:`FILTER_CONFIDENT` of its
  mass lies within the filter's ``confidence_radius_m`` of the estimate;
- ``none``: none of these. The estimate stays in the outputs as the filter's prediction, marked
  ``none``: no fix.

:data:`FILTER_CONFIDENT` was chosen on the shipped sample's lawnmower flights (retrieval only,
true compass), where every frame of smoothed confidence 0.95 or more was within 20 m.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from ..search.positions import CONFIDENCE_K, location_confidence, position_errors

FILTER_CONFIDENT = 0.95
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


def frame_stages(source: np.ndarray, fix_used: np.ndarray, confident: np.ndarray,
                 posterior_confidence: np.ndarray) -> np.ndarray:
    """The stage of each frame's estimate (module notes); ``source``: what each frame's fix was
    (``registered`` or ``given fix``) where the filter used one."""
    return np.where(np.asarray(fix_used, bool), np.asarray(source, dtype=object),
                    np.where(np.asarray(confident, bool), "retrieval",
                             np.where(np.asarray(posterior_confidence) >= FILTER_CONFIDENT,
                                      "filter", "none")))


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
    off, and per hole the frames after it until the first estimate within 20 m (1: the first
    frame after the hole; None: never), with the slowest recovery; a hole that ends the
    flight has no recovery."""
    edges = np.diff(np.concatenate([[0], off_map.astype(int), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)  # ends: exclusive
    recoveries = []
    for end in ends[ends < len(off_map)]:
        back = np.flatnonzero(errors[end:] < BEYOND_M)
        recoveries.append(int(back[0]) + 1 if len(back) else None)
    known = [r for r in recoveries if r is not None]
    return {
        "off_map_frames": int(off_map.sum()), "holes": len(starts),
        f"off_map_fixes_beyond_{BEYOND_M:g}m": int((off_map & fixed & ~(errors < BEYOND_M)).sum()),
        "recovery_frames": recoveries,
        "slowest_recovery_frames": (None if None in recoveries or not recoveries
                                    else max(known)),
    }
