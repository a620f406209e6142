"""One rule for "within X m" in every block of metrics.json (issue 36): strictly below X, as
DenseUAV's MA@X counts it. Each block is fed errors that sit exactly on its distances."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from g2cl.evaluation.registered import REGISTERED_WITHIN_M, registered_metrics
from g2cl.position.track import flight_metrics
from g2cl.position.track_stages import hole_metrics
from g2cl.position.views import TIMING_COLUMNS
from g2cl.search.calibration import Calibration, Platt
from g2cl.search.positions import WITHIN_M, WITHIN_RULE, error_summary, within
from geotiles.geodesy import EARTH_RADIUS_M

ON_THE_LINE = np.array([4.0, 5.0, 20.0, 50.0])  # 5, 20 and 50 m exactly: none is within them


def test_the_rule_is_strictly_below_and_says_so():
    assert "strictly below" in WITHIN_RULE
    assert within(ON_THE_LINE, 5.0) == 0.25 and within(ON_THE_LINE, 20.0) == 0.5
    summary = error_summary(ON_THE_LINE)
    assert [summary[f"within_{m}m"] for m in WITHIN_M] == [0.25, 0.5, 0.5, 0.75]


def test_the_registered_block_counts_alike():
    table = pd.DataFrame({"registered": [True] * 4, "location_id": list("abcd"),
                          "error_m": ON_THE_LINE, "top1_error_m": ON_THE_LINE,
                          **{f"reranked_location_{n}": list("abcd") for n in range(1, 6)},
                          **{c: 1.0 for c in TIMING_COLUMNS}})
    block = registered_metrics(table, k=5, matcher="sift")
    for key in ("localisation", "localisation_registered_only", "retrieval_top1_localisation"):
        assert {m: block[key][f"within_{m}m"] for m in REGISTERED_WITHIN_M} == {
            m: within(ON_THE_LINE, m) for m in REGISTERED_WITHIN_M}


def test_the_flights_block_counts_alike():
    """Frames placed due north of their truth, 4, 5.0001, 19.9999 and 20.0001 m."""
    errors = np.array([4.0, 5.0001, 19.9999, 20.0001])
    lat = np.degrees(errors / EARTH_RADIUS_M)
    table = pd.DataFrame({"time_s": np.arange(4.0), "true_lon": 0.0, "true_lat": 0.0,
                          **{f"{e}_lon": 0.0 for e in ("raw", "filtered", "smoothed")},
                          **{f"{e}_lat": lat for e in ("raw", "filtered", "smoothed")}})
    block = flight_metrics(table)["smoothed"]
    assert block["within_5m"] == 0.25 and block["within_20m"] == 0.75


def test_the_calibration_and_the_stages_count_twenty_metres_as_beyond():
    sure = Calibration({5.0: Platt(0.0, 10.0), 20.0: Platt(0.0, 10.0)}, "by hand", 4)
    block = sure.block(np.full(4, 0.9), ON_THE_LINE)
    assert block["confident_views"] == 4 and block["confident_beyond_20m"] == 2
    assert block["within_20m"]["reliability"][0]["observed"] == pytest.approx(0.5)
    found = hole_metrics(np.array([True, False]), np.array([True, True]), np.array([20.0, 20.0]))
    assert found["off_map_fixes_beyond_20m"] == 1 and found["recovery_frames"] == [None]
