"""Heading priors: hypotheses, the registration window, the merge of searches over bearings,
the heading carried along a flight and the headings CSV, each against a truth computed here
(the simulator's headings, a brute-force search, a hand-made sequence)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from g2cl.position.flight_headings import carried_headings
from g2cl.position.heading import HeadingPriors, wrap_deg
from g2cl.position.photos import headings_csv
from g2cl.position.register import RegisterConfig
from g2cl.position.views import TileCache, register_queries, uav_views
from g2cl.search.retrieval import search
from g2cl.search.rotations import search_hypotheses
from geotiles.errors import InputError
from geotiles.index import read_index
from tests.test_register import dataset, own_tiles  # noqa: F401  (the simulated scene)


def test_hypotheses_follow_the_priors_spread():
    priors = HeadingPriors(np.array([30.0, 30.0, np.nan, np.nan]), np.array([10.0, 60.0, np.nan, 0.0]),
                           flips=True, turns=4)
    bearings = priors.hypotheses()
    assert bearings[0].tolist() == [30.0, -150.0]  # narrow: the mean and its flip
    assert (bearings[1] % 360).tolist() == [30.0, 120.0, 210.0, 300.0]  # wide: turns around it
    assert (bearings[2] % 360).tolist() == [0.0, 90.0, 180.0, 270.0]  # none: turns from north
    assert np.isnan(bearings[3]).all() and len(bearings[3]) == 1  # as is (--unrotated)
    assert HeadingPriors.unknown(1, turns=8).hypotheses()[0].size == 8
    no_flip = HeadingPriors.known([30.0], 10.0, flips=False)
    assert no_flip.hypotheses()[0].tolist() == [30.0]


def test_the_registration_window_is_three_sigma_and_its_flip():
    priors = HeadingPriors.known([0.0, 0.0], [10.0, 20.0], flips=True)
    assert priors.allows(29.0, 0, 10.0) and not priors.allows(31.0, 0, 10.0)
    assert priors.allows(59.0, 1, 10.0) and not priors.allows(61.0, 1, 10.0)
    assert priors.allows(-178.0, 0, 10.0) and priors.allows(155.0, 0, 10.0)
    assert not HeadingPriors.known([0.0], 10.0, flips=False).allows(178.0, 0, 10.0)
    assert HeadingPriors.unknown(1).allows(97.0, 0, 10.0)
    assert HeadingPriors.known([0.0], 1.0).allows(9.0, 0, 10.0)  # never below the floor


@pytest.mark.parametrize("mean, sigma", [(np.inf, 10.0), (10.0, -1.0), (10.0, np.inf),
                                         (10.0, np.nan)])
def test_a_prior_that_is_not_a_number_is_refused(mean, sigma):
    with pytest.raises(ValueError, match="finite mean"):
        HeadingPriors.known([mean], sigma)


def test_search_over_bearings_equals_the_brute_force_best_bearing():
    rng = np.random.default_rng(3)
    gallery = rng.normal(size=(200, 16)).astype(np.float32)
    gallery /= np.linalg.norm(gallery, axis=1, keepdims=True)
    features = rng.normal(size=(7, 3, 16)).astype(np.float32)
    features /= np.linalg.norm(features, axis=2, keepdims=True)
    bias = rng.uniform(-0.1, 0, size=(7, 3))
    found, best = search_hypotheses(lambda q, k: search(q, gallery, k), features, 10, bias)
    brute = np.einsum("qrd,gd->qrg", features, gallery) + bias[:, :, None]
    scores = brute.max(axis=1)
    order = np.argsort(-scores, axis=1, kind="stable")[:, :10]
    assert np.array_equal(found.indices, order)
    assert np.allclose(found.scores, np.take_along_axis(scores, order, axis=1), atol=1e-5)
    assert np.array_equal(best, brute.max(axis=2).argmax(axis=1))


@pytest.mark.parametrize("turn", [90.0, 180.0])
def test_registration_recovers_a_view_turned_by_90_and_180_degrees(dataset, turn):  # noqa: F811
    """A compass off by a quarter or a half turn: with no prior (90) or a prior that covers
    flips (180), the fit is accepted and measures the simulator's true heading."""
    index = read_index(dataset)
    gallery = index.satellite().reset_index(drop=True)
    views = index.uav().reset_index(drop=True).iloc[:4]
    table = uav_views(index, views["tile_id"])
    truth = table["heading_deg"].to_numpy()
    if turn == 180.0:
        priors = HeadingPriors.known(truth + turn, 15.0, flips=True)
    else:
        priors = HeadingPriors.unknown(len(table))
    table["heading_deg"] = priors.turned_by()
    tiles = TileCache(index, gallery, RegisterConfig(k=1))
    found = register_queries(table, tiles, own_tiles(gallery, views), priors=priors)
    assert found["registered"].all(), found["failure"].tolist()
    assert np.abs(wrap_deg(found["corrected_heading_deg"] - truth)).max() < 1.0
    # The same compass without the prior's cover is refused, as before.
    narrow = HeadingPriors.known(truth + turn, 5.0, flips=False)
    table["heading_deg"] = narrow.turned_by()
    refused = register_queries(table, tiles, own_tiles(gallery, views), priors=narrow)
    assert not refused["registered"].any()
    assert refused["failure"].str.contains("beyond the heading uncertainty").all()


def test_a_registered_heading_is_carried_to_its_neighbours():
    # Frames 0-5 fly at 100 deg, then turn to 190; the compass is 30 deg off and reversed on 4.
    compass = np.array([130.0, 128.0, 133.0, 131.0, 310.0, 220.0])
    measured = np.array([100.0, np.nan, np.nan, np.nan, np.nan, np.nan])
    registered = np.array([True, False, False, False, False, False])
    carried = carried_headings(compass, measured, registered, reach=3, flips=True)
    assert carried[1:4].tolist() == [100.0, 100.0, 100.0]  # straight: the measured heading
    assert np.isnan(carried[4:]).all()  # beyond reach
    later = carried_headings(compass, np.array([np.nan, np.nan, np.nan, 100.0, np.nan, np.nan]),
                             ~np.isnan([np.nan, np.nan, np.nan, 100.0, np.nan, np.nan]), flips=True)
    assert later[4] == 100.0  # a reversed compass alone is not a turn
    assert later[5] == pytest.approx(100.0 + 89.0)  # the compass turned by 89 from frame 3
    assert np.isnan(carried_headings(compass, measured, np.zeros(6, bool))).all()


def test_headings_csv_names_images_by_path_or_name(tmp_path):
    (tmp_path / "a").mkdir()
    images = [tmp_path / "a" / "one.jpg", tmp_path / "two.jpg", tmp_path / "three.jpg"]
    pd.DataFrame({"image": ["a/one.jpg", "two.jpg"], "heading_deg": ["10", "20"],
                  "heading_sigma_deg": ["", "5"]}).to_csv(tmp_path / "h.csv", index=False)
    headings, sigmas = headings_csv(tmp_path / "h.csv", images)
    assert headings[:2].tolist() == [10.0, 20.0] and np.isnan(headings[2])
    assert np.isnan(sigmas[0]) and sigmas[1] == 5.0
    pd.DataFrame({"image": ["two.jpg"], "heading_deg": ["nan"]}).to_csv(tmp_path / "bad.csv",
                                                                        index=False)
    with pytest.raises(InputError, match="heading_deg has a value that is not a finite number "
                                         "on line 2"):
        headings_csv(tmp_path / "bad.csv", images)
    pd.DataFrame({"image": ["two.jpg"], "heading_deg": ["1"], "heading_sigma_deg": ["-3"]}).to_csv(
        tmp_path / "neg.csv", index=False)
    with pytest.raises(InputError, match="heading_sigma_deg has -3 on line 2, outside"):
        headings_csv(tmp_path / "neg.csv", images)


def test_registration_candidates_include_a_doubted_bearings_own_best_tiles():
    """Bearing 1 (a reversed compass) is penalised: its best tiles lose the merged top-k to
    bearing 0's, but still come after them, ceil(k / 2) of them, without repeats."""
    from g2cl.search.rotations import candidate_rows
    from g2cl.search.topk import SearchResult

    scores = np.array([[0.9, 0.8, 0.7, 0.6, 0.5, 0.1, 0.1, 0.1],   # bearing 0, over 8 tiles
                       [0.1, 0.1, 0.1, 0.1, 0.2, 0.85, 0.84, 0.83]])  # bearing 1

    def search(queries, k):  # queries: (1, D) holding which bearing they are
        row = scores[int(queries[0, 0])]
        order = np.argsort(-row, kind="stable")[:k]
        return SearchResult(order[None, :], row[order][None, :].astype(np.float32))

    features = np.array([[[0.0], [1.0]]], np.float32)
    bias = np.array([[0.0, -0.2]])
    rows = candidate_rows(search, features, 3, bias)
    # Merged with the penalty: 0.9, 0.8, 0.7 (bearing 1's 0.85 - 0.2 = 0.65 loses); then
    # bearing 1's own top 2: tiles 5 and 6.
    assert rows.tolist() == [[0, 1, 2, 5, 6]]
    assert candidate_rows(search, features, 3, np.zeros((1, 2))).tolist() == [[0, 5, 6]]


def test_a_frame_between_two_registered_frames_is_carried_from_either_side():
    turned = np.array([90.0, 90.0, 0.0, 0.0, 0.0])
    measured = np.array([91.0, np.nan, np.nan, np.nan, 2.0])
    registered = np.array([True, False, False, False, True])
    earlier = carried_headings(turned, measured, registered)
    later = carried_headings(turned, measured, registered, later=True)
    # Frames 1 and 3 have one nearest registered frame; frame 2 is two from each: the earlier
    # one's heading turned as the compass turned (90 deg), or with later the later one's.
    assert earlier[[1, 3]] == pytest.approx([91.0, 2.0]) and later[[1, 3]] == pytest.approx([91.0, 2.0])
    assert earlier[2] == pytest.approx(91.0 - 90.0) and later[2] == pytest.approx(2.0)
