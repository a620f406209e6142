"""Bridging the frames between two accepted fixes, for the smoothed track.

A frame with no accepted fix that lies between two accepted fixes (the one before it and the one
after it, both used by the filter) is estimated on the location grid alone, one grid spacing
coarse. After the flight the two fixes say more: the UAV went from the first to the second in
the time between them, so at the frame's time it was in the *lens* of points it can reach from
both at the filter's ``max_speed_m_s`` (within ``v (t - t_a)`` of the first fix and
``v (t_b - t)`` of the second). The bridge is the point of the straight, constant-speed path
between them at the frame's time, with a sigma of a third of the lens's half-width (plus the
fixes' own): the smoothed estimate takes it as it takes a fix (``hmm.estimate``: placed there
when the most probable location agrees with it), so a frame the grid puts on the wrong side of
a cell comes back onto the path, and one whose posterior says otherwise keeps the grid's.

Only pairs of fixes at most ``bridge_s`` seconds apart are bridged, and only when the second
is reachable from the first at ``max_speed_m_s`` (else one of them is wrong and no path joins
them). A bridge is used only where it says more than the grid: its sigma at most that of a
position uniform over one grid cell, ``spacing / sqrt 12`` (a long gap's lens is wider, and
the grid's estimate stands there). The filtered (online) estimate has no second fix yet and is
never bridged.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from geotiles.geodesy import haversine_m, unit_vectors


def lens_half_width(reach_a: float, reach_b: float, apart: float) -> float:
    """Half the width, across the line between two centres ``apart`` metres apart, of the lens
    of points within ``reach_a`` of the first and ``reach_b`` of the second (0 where the circles
    only touch or one lies inside the other at the line)."""
    if apart <= 0:
        return min(reach_a, reach_b)
    along = (apart * apart + reach_a * reach_a - reach_b * reach_b) / (2.0 * apart)
    if not 0.0 <= along <= apart:  # the lens's widest chord lies outside the segment
        return 0.0 if reach_a + reach_b <= apart else min(reach_a, reach_b)
    return math.sqrt(max(reach_a * reach_a - along * along, 0.0))


def reachable(first: ArrayLike, second: ArrayLike, seconds: float, max_speed_m_s: float,
              sigmas: float = 0.0) -> bool:
    """Whether a UAV at fix ``first`` (lon, lat, sigma_m) can be at fix ``second`` ``seconds``
    later at ``max_speed_m_s``, each fix allowed ``sigmas`` of its own sigma."""
    apart = float(haversine_m(first[0], first[1], second[0], second[1]))
    return apart <= max_speed_m_s * seconds + sigmas * math.hypot(first[2], second[2])


def bridge_fixes(time_s: np.ndarray, fixes: np.ndarray, used: np.ndarray, *,
                 max_speed_m_s: float, bridge_s: float, max_sigma_m: float = math.inf) -> np.ndarray:
    """(F, 3) lon, lat, sigma_m of each frame's bridge (module notes); NaN rows where a frame
    has an accepted fix of its own, lies before the first or after the last, its two fixes
    are more than ``bridge_s`` apart or not reachable one from the other, or its bridge's sigma
    exceeds ``max_sigma_m``."""
    bridges = np.full((len(time_s), 3), np.nan)
    anchors = np.flatnonzero(np.asarray(used, bool))
    if bridge_s <= 0 or len(anchors) < 2:
        return bridges
    for a, b in zip(anchors[:-1], anchors[1:]):
        gap = time_s[b] - time_s[a]
        if b - a < 2 or gap > bridge_s:
            continue
        apart = float(haversine_m(fixes[a, 0], fixes[a, 1], fixes[b, 0], fixes[b, 1]))
        if apart > max_speed_m_s * gap:  # reachable(), its distance kept for the lens
            continue
        ends = unit_vectors(fixes[[a, b], 0], fixes[[a, b], 1])
        for t in range(a + 1, b):
            share = (time_s[t] - time_s[a]) / gap
            point = (1.0 - share) * ends[0] + share * ends[1]
            lon = math.degrees(math.atan2(point[1], point[0]))
            lat = math.degrees(math.atan2(point[2], math.hypot(point[0], point[1])))
            width = lens_half_width(max_speed_m_s * (time_s[t] - time_s[a]),
                                    max_speed_m_s * (time_s[b] - time_s[t]), apart)
            sigma = width / 3.0 + max(fixes[a, 2], fixes[b, 2])
            if sigma <= max_sigma_m:
                bridges[t] = (lon, lat, sigma)
    return bridges
