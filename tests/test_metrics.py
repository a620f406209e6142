"""Metrics on hand-made rankings whose values are worked out by hand in the comments."""

import math

import numpy as np
import pandas as pd
import pytest

from g2cl.search.metrics import (
    DENSEUAV_EARTH_RADIUS_M,
    average_precision,
    first_hit_positions,
    metrics_from_rankings,
    rankings_frame,
    recall_at_k,
    sdm_at_k,
)
from g2cl.search.positions import error_summary, position_errors, refined_positions
from g2cl.search.retrieval import positives_from_labels, search
from geotiles.errors import InputError

MEAN_RADIUS_M = 6_371_008.8
# 2**-13 degrees: exact in float32 next to 120 (step 2**-17) and 30 (step 2**-19), so the
# float32 cast DenseUAV makes changes nothing and hand values hold in both precisions.
STEP = 2.0**-13


def test_recall_counts_a_query_when_its_location_is_in_the_top_k():
    ranked = np.array([["A", "B", "C"], ["B", "A", "A"], ["C", "C", "B"]])
    queries = np.array(["A", "A", "A"])
    # First hits at positions 0, 1 and none.
    np.testing.assert_array_equal(first_hit_positions(ranked, queries), [0, 1, -1])
    assert recall_at_k(ranked, queries, ks=(1, 2, 3)) == {1: 1 / 3, 2: 2 / 3, 3: 2 / 3}
    with pytest.raises(ValueError, match="depth"):
        recall_at_k(ranked, queries, ks=(5,))


def university1652_ap(is_positive):
    """University-1652's compute_mAP, written as a loop over the ranked list."""
    positions = np.flatnonzero(is_positive)
    ap = 0.0
    for found, position in enumerate(positions):
        before = 1.0 if position == 0 else found / position
        ap += (before + (found + 1) / (position + 1)) / 2 / len(positions)
    return ap


def test_average_precision_by_hand():
    positions = np.array([[0, 2, -1], [1, -1, -1], [3, -1, 1], [-1, -1, -1]])
    # [0, 2]: step 1 (1 + 1/1)/2 = 1, step 2 (1/2 + 2/3)/2 = 7/12; AP = (1 + 7/12)/2 = 19/24.
    # [1]: (0/1 + 1/2)/2 = 1/4.
    # [1, 3] (unsorted, padded): (0 + 1/2)/2 = 1/4 and (1/3 + 2/4)/2 = 5/12; AP = 1/3.
    # no positive: 0, as University-1652 returns for it.
    np.testing.assert_allclose(average_precision(positions), [19 / 24, 1 / 4, 1 / 3, 0.0])


def test_average_precision_matches_the_reference_loop_on_random_rankings():
    rng = np.random.default_rng(5)
    is_positive = rng.random((50, 30)) < 0.15
    is_positive[:, 7] |= ~is_positive.any(axis=1)
    positions = np.full((50, 30), -1)
    for row, flags in enumerate(is_positive):
        found = rng.permutation(np.flatnonzero(flags))  # order must not matter
        positions[row, : len(found)] = found
    expected = [university1652_ap(flags) for flags in is_positive]
    np.testing.assert_allclose(average_precision(positions), expected, rtol=1e-12)


def test_sdm_by_hand():
    a = 5000 * STEP  # exp(-s d) for d = one STEP is exp(-a)
    query = np.array([[120.0, 30.0], [120.0, 30.0]])
    ranked = np.array([
        [[120.0, 30.0], [120.0 + STEP, 30.0], [120.0, 30.0 + 2 * STEP]],
        [[120.0 + 3 * STEP, 30.0 + 4 * STEP], [120.0, 30.0], [120.0, 30.0]],
    ])
    # Query 0: d = 0, 1, 2 steps. SDM@1 = 1; SDM@3 = (1 + 2/3 e^-a + 1/3 e^-2a) / (1 + 2/3 + 1/3).
    # Query 1: d = 5 steps (3-4-5 triangle), 0, 0.
    #          SDM@1 = e^-5a; SDM@3 = (e^-5a + 2/3 + 1/3) / 2.
    sdm1 = (1 + math.exp(-5 * a)) / 2
    sdm3 = ((1 + 2 / 3 * math.exp(-a) + 1 / 3 * math.exp(-2 * a)) / 2
            + (math.exp(-5 * a) + 1) / 2) / 2
    for dtype in (np.float32, np.float64):
        result = sdm_at_k(ranked, query, ks=(1, 3), coordinate_dtype=dtype)
        assert result[1] == pytest.approx(sdm1, rel=1e-6)
        assert result[3] == pytest.approx(sdm3, rel=1e-6)


def test_sdm_rounds_coordinates_to_float32_as_denseuav_does():
    ranked = np.array([[[120.0001, 30.0]]])
    query = np.array([[120.0, 30.0]])
    # float32(120.0001) - 120 is a multiple of the float32 step 2**-17 near 120, not 1e-4.
    rounded = float(np.float32(120.0001)) - 120.0
    assert rounded != pytest.approx(1e-4, rel=1e-3)
    assert sdm_at_k(ranked, query, ks=(1,))[1] == pytest.approx(math.exp(-5000 * rounded),
                                                                 rel=1e-6)
    assert sdm_at_k(ranked, query, ks=(1,), coordinate_dtype=np.float64)[1] == pytest.approx(
        math.exp(-5000 * 1e-4), rel=1e-9)


def test_position_errors_use_the_stated_radius():
    # One degree of latitude is R * pi / 180.
    errors = position_errors([[10.0, 1.0]], [[10.0, 0.0]])
    assert errors[0] == pytest.approx(MEAN_RADIUS_M * math.pi / 180, rel=1e-12)
    denseuav = position_errors([[10.0, 1.0]], [[10.0, 0.0]],
                                   earth_radius_m=DENSEUAV_EARTH_RADIUS_M)
    assert denseuav[0] == pytest.approx(111_319.4908, abs=1e-3)


def test_error_summary_by_hand():
    summary = error_summary([1.0, 4.0, 5.0, 12.0, 60.0])
    # mean 82 / 5; median 5; p90 at 0.9 * 4 = 3.6 between 12 and 60: 12 + 0.6 * 48 = 40.8.
    # MA@m counts errors strictly below m: 5 m -> {1, 4}, 10 m -> {1, 4, 5}, 20 and 50 m -> 4 of 5.
    assert summary == pytest.approx({"mean_m": 16.4, "median_m": 5.0, "p90_m": 40.8, "max_m": 60.0,
                                     "within_5m": 0.4, "within_10m": 0.6,
                                     "within_20m": 0.8, "within_50m": 0.8})


def test_refined_position_is_the_weighted_mean_on_the_sphere():
    delta = 1e-3
    ranked = np.array([
        [[0.0, 0.0], [0.0, delta], [50.0, 50.0]],
        [[179.999, 0.0], [-179.999, 0.0], [0.0, 0.0]],
        [[5.0, 5.0], [6.0, 6.0], [7.0, 7.0]],
    ])
    scores = np.array([[0.75, 0.25, -0.5], [0.5, 0.5, 0.0], [-0.1, -0.2, -0.3]])
    refined = refined_positions(ranked, scores, k=3)
    # Row 0: the negative score weighs nothing; 3:1 between two points on the meridian. The
    # sum 0.75 (1, 0, 0) + 0.25 (cos d, 0, sin d) has latitude atan2(0.25 sin d, 0.75 + 0.25 cos d).
    d = math.radians(delta)
    expected_lat = math.degrees(math.atan2(0.25 * math.sin(d), 0.75 + 0.25 * math.cos(d)))
    assert refined[0] == pytest.approx([0.0, expected_lat], abs=1e-12)
    # Row 1: halfway across the antimeridian is 180, not the 0 a mean of degrees would give.
    assert abs(refined[1, 0]) == pytest.approx(180.0, abs=1e-9)
    assert refined[1, 1] == pytest.approx(0.0, abs=1e-12)
    # Row 2: nothing scores above 0, so the top-1 position stands.
    assert refined[2] == pytest.approx([5.0, 5.0], abs=1e-12)


def hand_tables():
    locations = pd.DataFrame({"location_id": ["L0", "L1", "L2"],
                              "lon": [120.0, 120.0 + STEP, 120.0],
                              "lat": [30.0, 30.0, 30.0 + 2 * STEP]})
    gallery = pd.DataFrame({"tile_id": ["t0", "t1", "t2", "t3"],
                            "location_id": ["L0", "L1", "L2", "L0"],
                            "lon": [120.0, 120.0 + STEP, 120.0, 120.0],
                            "lat": [30.0, 30.0, 30.0 + 2 * STEP, 30.0]})
    queries = pd.DataFrame({"query_id": ["q0", "q1"], "location_id": ["L0", "L1"],
                            "lon": [120.0, 120.0 + STEP], "lat": [30.0, 30.0]})
    rankings = pd.DataFrame({
        "query_id": ["q1"] * 4 + ["q0"] * 4,  # any row order
        "rank": [1, 2, 3, 4, 4, 3, 2, 1],
        "tile_id": ["t1", "t3", "t2", "t0", "t3", "t2", "t0", "t1"],
        "location_id": ["L1", "L0", "L2", "L0", "L0", "L2", "L0", "L1"],
        "score": [0.95, 0.3, 0.2, -0.1, 0.1, 0.5, 0.8, 0.9],
    })
    return rankings, queries, gallery, locations


def test_metrics_from_rankings_by_hand():
    rankings, queries, gallery, locations = hand_tables()
    metrics = metrics_from_rankings(rankings, queries, gallery, locations, refine_k=1)
    a = 5000 * STEP
    # q0 ranks L1, L0, L2, L0; q1 ranks L1, L0, L2, L0.
    # Recall@1: q0 misses, q1 hits -> 1/2 (K = 5 and 10 exceed the depth of 4: left out).
    assert metrics["ranking_depth"] == 4 and "recall@5" not in metrics
    assert metrics["recall@1"] == 0.5
    # AP: q0's positives t0, t3 at positions 1 and 3 -> (1/4 + 5/12) / 2 = 1/3; q1's t1 at 0 -> 1.
    assert metrics["ap"] == pytest.approx((1 / 3 + 1) / 2)
    assert metrics["ap_source"] == "rankings"
    # SDM@1: q0's top-1 is one STEP east (e^-a), q1's is its own location (1).
    assert metrics["sdm@1"] == pytest.approx((math.exp(-a) + 1) / 2, rel=1e-6)
    # SDM@3, weights 1, 2/3, 1/3: q0 sees d = 1, 0, 2 steps; q1 sees 0, 1, sqrt(5) steps.
    q0 = (math.exp(-a) + 2 / 3 + math.exp(-2 * a) / 3) / 2
    q1 = (1 + 2 / 3 * math.exp(-a) + math.exp(-math.sqrt(5) * a) / 3) / 2
    assert metrics["sdm@3"] == pytest.approx((q0 + q1) / 2, rel=1e-6)
    # Top-1 error: q0 is one STEP of longitude off along the 30th parallel, i.e. the
    # great-circle 2 R asin(cos 30 sin(STEP / 2)) (about 11.75 m); q1 is exact.
    half_step = math.sin(math.radians(STEP) / 2)
    miss = 2 * MEAN_RADIUS_M * math.asin(math.cos(math.radians(30)) * half_step)
    top1 = metrics["localisation"]["top1"]
    assert top1 == pytest.approx({"mean_m": miss / 2, "median_m": miss / 2, "p90_m": 0.9 * miss, "max_m": miss,
                                  "within_5m": 0.5, "within_10m": 0.5,
                                  "within_20m": 1.0, "within_50m": 1.0})
    assert metrics["localisation"]["refined_top1"] == pytest.approx(top1)


def test_ap_comes_from_the_search_or_is_reported_missing():
    rankings, queries, gallery, locations = hand_tables()
    with_ap = queries.assign(ap=[0.2, 0.4])
    metrics = metrics_from_rankings(rankings, with_ap, gallery, locations)
    assert metrics["ap"] == pytest.approx(0.3) and metrics["ap_source"] == "search"
    # Cut to depth 2, q0's second positive (rank 4) is gone: the rankings cannot give its AP.
    shallow = rankings[rankings["rank"] <= 2]
    metrics = metrics_from_rankings(shallow, queries, gallery, locations)
    assert metrics["ap"] is None and metrics["ap_source"] is None
    assert metrics["recall@1"] == 0.5


def test_search_positions_and_full_rankings_give_the_same_ap():
    rng = np.random.default_rng(6)
    gallery_locations = np.array([f"L{i % 7}" for i in range(30)])
    query_locations = np.array([f"L{i % 7}" for i in range(12)])
    query_features = rng.standard_normal((12, 8)).astype(np.float32)
    gallery_features = rng.standard_normal((30, 8)).astype(np.float32)
    positives = positives_from_labels(query_locations, gallery_locations)
    result = search(query_features, gallery_features, 30, positives=positives, gallery_chunk=11)

    tile_ids = np.array([f"t{i}" for i in range(30)])
    lon = 120.0 + rng.random(7) * 1e-3
    lat = 30.0 + rng.random(7) * 1e-3
    locations = pd.DataFrame({"location_id": [f"L{i}" for i in range(7)], "lon": lon, "lat": lat})
    gallery = pd.DataFrame({"tile_id": tile_ids, "location_id": gallery_locations,
                            "lon": lon[np.arange(30) % 7], "lat": lat[np.arange(30) % 7]})
    query_ids = [f"q{i}" for i in range(12)]
    queries = pd.DataFrame({"query_id": query_ids, "location_id": query_locations,
                            "lon": lon[np.arange(12) % 7], "lat": lat[np.arange(12) % 7]})
    rankings = rankings_frame(query_ids, result.indices, result.scores, tile_ids,
                              gallery_locations)

    metrics = metrics_from_rankings(rankings, queries, gallery, locations)
    assert metrics["ap_source"] == "rankings"
    assert metrics["ap"] == pytest.approx(average_precision(result.positive_positions).mean())
    ranked_locations = gallery_locations[result.indices]
    assert metrics["recall@5"] == recall_at_k(ranked_locations, query_locations, (5,))[5]


@pytest.mark.parametrize("change,message", [
    (lambda r: r.drop(columns="score"), "lacks the column"),
    (lambda r: r.assign(rank=r["rank"].replace(4, 3)), "does not have each rank 1..4"),
    (lambda r: r.assign(tile_id=r["tile_id"].replace("t2", "t9")), "'t9' is not in the gallery"),
    (lambda r: r.assign(location_id=r["location_id"].replace("L2", "L1")), "differs from"),
    (lambda r: r.assign(query_id=r["query_id"].replace("q1", "q7")), "'q7' is not in the queries"),
    (lambda r: r[r["query_id"] != "q1"], "'q1' has no rankings"),
])
def test_inconsistent_tables_raise_input_error_naming_the_file(change, message):
    rankings, queries, gallery, locations = hand_tables()
    with pytest.raises(InputError, match=message) as caught:
        metrics_from_rankings(change(rankings), queries, gallery, locations,
                              source="run/rankings.csv")
    assert caught.value.path == "run/rankings.csv"


def test_refined_position_with_a_temperature_uses_softmax_weights():
    # Two images 0.002 deg apart on the equator; scores 0.9 and 0.8 at temperature 0.05 give the
    # second the weight exp(-0.1 / 0.05) = e^-2 against the first's 1.
    ranked = np.array([[[0.0, 0.0], [0.002, 0.0]]])
    scores = np.array([[0.9, 0.8]])
    refined = refined_positions(ranked, scores, k=2, temperature=0.05)
    share = math.exp(-2) / (1 + math.exp(-2))
    assert refined[0, 0] == pytest.approx(0.002 * share, abs=1e-12)
    plain = refined_positions(ranked, scores, k=2)
    assert plain[0, 0] == pytest.approx(0.002 * 0.8 / 1.7, abs=1e-12)
