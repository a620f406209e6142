"""Bridging the frames between two accepted fixes (g2cl.position.bridge): the lens by hand, the
path point against pyproj's geodesic, the refusals, and the smoothed track placed on the path."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from pyproj import Geod

from g2cl.position.bridge import bridge_fixes, lens_half_width
from g2cl.position.hmm import track
from geotiles.geodesy import haversine_m
from tests.test_track import CHAIN, METRE_DEG, chain

GEOD = Geod(ellps="WGS84")


def test_the_lens_half_width_by_hand():
    # Circles of 100 m, 150 m apart: the common chord is 75 m from each, half of it sqrt(100² - 75²).
    assert lens_half_width(100.0, 100.0, 150.0) == pytest.approx(math.sqrt(100**2 - 75**2))
    # 60 m and 100 m, 120 m apart: the chord is (120² + 60² - 100²) / 240 = 33.3 m along.
    along = (120**2 + 60**2 - 100**2) / 240
    assert lens_half_width(60.0, 100.0, 120.0) == pytest.approx(math.sqrt(60**2 - along**2))
    assert lens_half_width(50.0, 50.0, 100.0) == pytest.approx(0.0, abs=1e-9)  # touching
    assert lens_half_width(30.0, 200.0, 100.0) == 30.0  # the small circle inside the large one
    assert lens_half_width(30.0, 40.0, 0.0) == 30.0


def test_a_frame_between_two_fixes_is_bridged_on_the_constant_speed_path():
    lon0, lat0 = 85.52, 27.63
    lon1, lat1, _ = GEOD.fwd(lon0, lat0, 60.0, 150.0)  # 150 m to the north-east in 10 s
    fixes = np.array([[lon0, lat0, 2.0], [np.nan] * 3, [np.nan] * 3, [lon1, lat1, 3.0]])
    times = np.array([0.0, 2.5, 5.0, 10.0])
    used = np.array([True, False, False, True])
    bridges = bridge_fixes(times, fixes, used, max_speed_m_s=20.0, bridge_s=30.0)
    assert np.isnan(bridges[[0, 3]]).all()
    for t, share in ((1, 0.25), (2, 0.5)):
        lon, lat, _ = GEOD.fwd(lon0, lat0, 60.0, 150.0 * share)
        assert haversine_m(bridges[t, 0], bridges[t, 1], lon, lat) < 0.05
    # At 5 s: 100 m of reach from each end, 150 m apart; sigma a third of it plus the larger fix's.
    assert bridges[2, 2] == pytest.approx(math.sqrt(100**2 - 75**2) / 3 + 3.0, rel=1e-3)


def test_no_bridge_off_too_long_or_between_fixes_no_flight_could_join():
    times = np.array([0.0, 5.0, 10.0])
    used = np.array([True, False, True])
    near = np.array([[85.52, 27.63, 2.0], [np.nan] * 3, [85.52 + 150 * METRE_DEG, 27.63, 2.0]])
    assert np.isfinite(bridge_fixes(times, near, used, max_speed_m_s=20.0, bridge_s=10.0)[1]).all()
    assert np.isnan(bridge_fixes(times, near, used, max_speed_m_s=20.0, bridge_s=0.0)).all()
    assert np.isnan(bridge_fixes(times, near, used, max_speed_m_s=20.0, bridge_s=9.0)).all()
    # 150 m (of longitude at 27.6 deg: about 133 m) in 10 s needs 13.3 m/s: not at 10 m/s.
    assert np.isnan(bridge_fixes(times, near, used, max_speed_m_s=10.0, bridge_s=10.0)).all()
    assert np.isnan(bridge_fixes(times, near, np.array([True, False, False]), max_speed_m_s=20.0,
                                 bridge_s=10.0)).all()


def test_the_smoothed_track_sits_on_the_bridge_and_the_filtered_one_does_not_move():
    # Five states 10 m apart; fixes of sigma 0.5 m at 4 m (t = 0) and 24 m (t = 2), at up to
    # 10.5 m/s; the middle frame's own retrieval says state 1 (10 m). The bridge is at 14 m with
    # sigma sqrt(10.5² - 10²) / 3 + 0.5 = 1.6 m, below the cell's 10 / sqrt 12 = 2.9 m; the
    # mode (state 1) agrees with it (4 m from it, within 7.1 + 4.7 m), so the smoothed estimate
    # of a neighbourhood of the mode alone is the bridge itself.
    config = dataclasses.replace(CHAIN, max_speed_m_s=10.5, estimate_spacings=0.0)
    likelihoods = np.array([[1, 1, 1, 1, 1], [0.2, 1, 0.2, 0.2, 0.2], [1, 1, 1, 1, 1]], float)
    fixes = np.array([[4 * METRE_DEG, 0.0, 0.5], [np.nan] * 3, [24 * METRE_DEG, 0.0, 0.5]])
    times = [0.0, 1.0, 2.0]
    off = track(chain(), likelihoods, times, config, fixes=fixes)
    on = track(chain(), likelihoods, times, dataclasses.replace(config, bridge_s=5.0), fixes=fixes)
    assert on.fix_used.tolist() == off.fix_used.tolist() == [True, False, True]
    assert on.smoothed[1, 0] / METRE_DEG == pytest.approx(14.0, abs=1e-6)
    assert abs(off.smoothed[1, 0] / METRE_DEG - 14.0) > 0.5
    assert not on.smoothed_on_fix[1] and on.smoothed_on_fix[[0, 2]].all()
    np.testing.assert_array_equal(on.filtered, off.filtered)
    np.testing.assert_array_equal(on.smoothed[[0, 2]], off.smoothed[[0, 2]])


def test_a_bridge_less_precise_than_the_grid_cell_is_not_used():
    # Fixes 150 m apart in 10 s at up to 20 m/s: the middle frame's lens is 66.1 m wide each
    # side, sigma 66.1 / 3 + 2 = 24.0 m. A 60 m grid's cell has sigma 60 / sqrt 12 = 17.3 m.
    times = np.array([0.0, 5.0, 10.0])
    used = np.array([True, False, True])
    fixes = np.array([[0.0, 0.0, 2.0], [np.nan] * 3, [150 * METRE_DEG, 0.0, 2.0]])
    kept = bridge_fixes(times, fixes, used, max_speed_m_s=20.0, bridge_s=10.0, max_sigma_m=100 / math.sqrt(12))
    assert kept[1, 2] == pytest.approx(math.sqrt(100**2 - 75**2) / 3 + 2.0)
    assert np.isnan(bridge_fixes(times, fixes, used, max_speed_m_s=20.0, bridge_s=10.0,
                                 max_sigma_m=60 / math.sqrt(12))).all()
