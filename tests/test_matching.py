"""The registration's feature matching and its geodesy, against independent truth: mutual
ratio-test matches against a brute force over scipy's distances; points east and north of a
centre against pyproj's azimuthal equidistant transform."""

import numpy as np
import pytest
from scipy.spatial.distance import cdist

from g2cl.position.features import mutual_ratio_matches
from geotiles.geodesy import from_local, to_local


def _brute_force(a, b, ratio):
    distances = cdist(a.astype(np.float64), b.astype(np.float64))
    pairs = []
    for row, line in enumerate(distances):
        order = np.argsort(line, kind="stable")
        best, second = line[order[0]], line[order[1]]
        if best < ratio * second and np.argmin(distances[:, order[0]]) == row:
            pairs.append((row, order[0]))
    return np.array(pairs, np.intp).reshape(-1, 2)


@pytest.mark.parametrize("sizes", [(40, 300), (2, 2), (300, 40)])
def test_matches_equal_a_brute_force(sizes):
    rng = np.random.default_rng(sum(sizes))
    a = rng.random((sizes[0], 16), dtype=np.float32)
    b = np.concatenate([a[: sizes[1] // 2] + rng.normal(0, 0.01, (min(sizes[1] // 2, sizes[0]), 16)),
                        rng.random((sizes[1] - min(sizes[1] // 2, sizes[0]), 16))]).astype(np.float32)
    got = mutual_ratio_matches(a, b, 0.8)
    assert np.array_equal(got, _brute_force(a, b, 0.8))
    assert len(got) > 0


def test_fewer_than_two_descriptors_match_nothing():
    assert mutual_ratio_matches(np.zeros((1, 8), np.float32), np.ones((5, 8), np.float32), 0.8).shape == (0, 2)


def test_from_local_is_the_azimuthal_equidistant_inverse():
    east = np.array([-400.0, 400.0, 400.0, -400.0, 0.0, 0.0, 1234.5])
    north = np.array([400.0, 400.0, -400.0, -400.0, 100.0, 0.0, -50.0])
    for lon, lat in ((85.52, 27.63), (-97.1, 47.9), (39.2, -6.1), (179.99, 70.0)):
        lons, lats = from_local(lon, lat, east, north)
        expected_lons, expected_lats = to_local(lon, lat).transform(east, north, direction="INVERSE")
        assert np.allclose(lons, expected_lons, atol=1e-10, rtol=0)
        assert np.allclose(lats, expected_lats, atol=1e-10, rtol=0)
