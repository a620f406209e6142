"""Neighbour sets against brute force, and haversine against pyproj's geodesic on a sphere."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from pyproj import Geod
from shapely.geometry import box

from geotiles.errors import InputError
from geotiles.geodesy import EARTH_RADIUS_M, haversine_m, unit_vectors
from geotiles.index import (
    make_locations,
    make_tiles,
    read_index,
    update_index,
    write_index,
)
from geotiles.neighbours import (
    compute_neighbours,
    nearest_neighbours,
    neighbour_table,
    neighbour_tensors,
)

SPHERE = Geod(a=EARTH_RADIUS_M, b=EARTH_RADIUS_M)


def brute_force(lon, lat, k):
    """All-pairs haversine, self excluded by index, stable sort: the reference kNN."""
    lon = np.asarray(lon, dtype=np.float64)
    lat = np.asarray(lat, dtype=np.float64)
    distance = haversine_m(lon[:, None], lat[:, None], lon[None, :], lat[None, :])
    np.fill_diagonal(distance, np.inf)
    order = np.argsort(distance, axis=1, kind="stable")[:, :k]
    return order, np.take_along_axis(distance, order, axis=1)


def assert_valid_knn(lon, lat, k, neighbour_index, distance_m):
    """Holds whatever way ties were broken: right distances, no self, no repeats, k-th = truth."""
    lon = np.asarray(lon, dtype=np.float64)
    lat = np.asarray(lat, dtype=np.float64)
    _, truth = brute_force(lon, lat, k)
    rows = np.arange(len(lon))[:, None]
    assert neighbour_index.shape == distance_m.shape == (len(lon), k)
    assert not (neighbour_index == rows).any()
    assert all(len(set(row)) == k for row in neighbour_index)
    recomputed = haversine_m(lon[rows], lat[rows], lon[neighbour_index], lat[neighbour_index])
    np.testing.assert_allclose(distance_m, recomputed, rtol=0, atol=1e-6)
    np.testing.assert_allclose(distance_m, truth, rtol=1e-12, atol=1e-6)
    assert (np.diff(distance_m, axis=1) >= 0).all()


def random_sphere(rng, count):
    """Uniform on the sphere (uniform in sin(lat)), so the poles are as dense as the equator."""
    return rng.uniform(-180, 180, count), np.degrees(np.arcsin(rng.uniform(-1, 1, count)))


# --- haversine ------------------------------------------------------------------------------

def test_haversine_hand_values():
    quarter_meridian = EARTH_RADIUS_M * math.pi / 2
    assert haversine_m(0, 0, 0, 90) == pytest.approx(quarter_meridian, rel=1e-15)
    assert haversine_m(12.5, -90, -77, 90) == pytest.approx(2 * quarter_meridian, rel=1e-15)
    # 0.02 degrees of equator, straight across the antimeridian rather than round the world.
    assert haversine_m(179.99, 0, -179.99, 0) == pytest.approx(
        EARTH_RADIUS_M * math.radians(0.02), rel=1e-9)
    assert haversine_m(3.0, 45.0, 3.0, 45.0) == 0.0


def test_haversine_matches_pyproj_sphere_including_tiny_and_antipodal():
    rng = np.random.default_rng(1)
    lon1, lat1 = random_sphere(rng, 2000)
    lon2, lat2 = random_sphere(rng, 2000)
    _, _, expected = SPHERE.inv(lon1, lat1, lon2, lat2)
    np.testing.assert_allclose(haversine_m(lon1, lat1, lon2, lat2), expected, rtol=1e-9)

    # 1 cm to 1 km apart: the haversine form keeps relative precision at small separations.
    offset = rng.uniform(1e-7, 1e-2, 500)
    _, _, expected_small = SPHERE.inv(lon1[:500], lat1[:500] * 0.9, lon1[:500] + offset,
                                      lat1[:500] * 0.9)
    np.testing.assert_allclose(
        haversine_m(lon1[:500], lat1[:500] * 0.9, lon1[:500] + offset, lat1[:500] * 0.9),
        expected_small, rtol=1e-7)

    # Exactly and nearly antipodal: no NaN, half the circumference.
    near = haversine_m(lon1[:100], lat1[:100], lon1[:100] + 180 - 1e-9, -lat1[:100])
    assert np.isfinite(near).all()
    np.testing.assert_allclose(near, EARTH_RADIUS_M * math.pi, rtol=1e-6)


def test_unit_vectors_are_unit_and_chord_orders_like_haversine():
    rng = np.random.default_rng(2)
    lon, lat = random_sphere(rng, 500)
    vectors = unit_vectors(lon, lat)
    np.testing.assert_allclose(np.linalg.norm(vectors, axis=1), 1.0, rtol=1e-15)
    chord = np.linalg.norm(vectors[1:] - vectors[0], axis=1)
    angle = haversine_m(lon[0], lat[0], lon[1:], lat[1:]) / EARTH_RADIUS_M
    np.testing.assert_allclose(chord, 2 * np.sin(angle / 2), atol=1e-12)


# --- nearest_neighbours against brute force --------------------------------------------------

def test_random_global_points_identical_to_brute_force():
    rng = np.random.default_rng(3)
    lon, lat = random_sphere(rng, 1500)
    neighbour_index, distance_m = nearest_neighbours(lon, lat, 8)
    expected_index, expected_distance = brute_force(lon, lat, 8)
    np.testing.assert_array_equal(neighbour_index, expected_index)
    np.testing.assert_allclose(distance_m, expected_distance, rtol=1e-12)
    assert neighbour_index.dtype == np.int64 and distance_m.dtype == np.float64


@pytest.mark.parametrize("pole", [90.0, -90.0])
def test_points_near_a_pole_identical_to_brute_force(pole):
    rng = np.random.default_rng(4 if pole > 0 else 5)
    toward_equator = -np.sign(pole)
    # The first two are 0.002 deg apart straight over the pole, 180 deg apart in longitude;
    # the third shares the first one's longitude but is 0.003 deg from it.
    lon = np.concatenate([[0.0, 180.0, 0.0], rng.uniform(-180, 180, 800)])
    lat = np.concatenate([pole + toward_equator * np.array([0.001, 0.001, 0.004]),
                          pole + toward_equator * rng.uniform(0.01, 2, 800)])
    neighbour_index, distance_m = nearest_neighbours(lon, lat, 6)
    expected_index, expected_distance = brute_force(lon, lat, 6)
    np.testing.assert_array_equal(neighbour_index, expected_index)
    np.testing.assert_allclose(distance_m, expected_distance, rtol=1e-12)
    assert neighbour_index[0, 0] == 1 and neighbour_index[1, 0] == 0
    assert distance_m[0, 0] == pytest.approx(EARTH_RADIUS_M * math.radians(0.002), rel=1e-9)


def test_points_on_the_pole_with_different_longitudes_are_one_place():
    lon = np.array([0.0, 90.0, -135.0, 10.0, 10.0])
    lat = np.array([90.0, 90.0, 90.0, 89.0, 88.0])
    neighbour_index, distance_m = nearest_neighbours(lon, lat, 2)
    np.testing.assert_allclose(distance_m[:3], 0.0, atol=1e-6)
    assert set(neighbour_index[0]) == {1, 2}
    assert distance_m[3, 0] == pytest.approx(EARTH_RADIUS_M * math.radians(1), rel=1e-12)
    assert_valid_knn(lon, lat, 2, neighbour_index, distance_m)


def test_antimeridian_neighbour_is_found_across_it():
    # 179.99 is 0.02 deg from -179.99 across the line, 0.03 deg from 179.96 on its own side.
    lon = np.array([179.99, -179.99, 179.96, -179.95])
    lat = np.zeros(4)
    neighbour_index, distance_m = nearest_neighbours(lon, lat, 1)
    np.testing.assert_array_equal(neighbour_index[:, 0], [1, 0, 0, 1])
    assert distance_m[0, 0] == pytest.approx(EARTH_RADIUS_M * math.radians(0.02), rel=1e-9)


def test_cluster_straddling_the_antimeridian_identical_to_brute_force():
    rng = np.random.default_rng(6)
    lon = (rng.uniform(179.5, 180.5, 1000) + 180) % 360 - 180
    lat = rng.uniform(-60, 60, 1000)
    neighbour_index, distance_m = nearest_neighbours(lon, lat, 10)
    expected_index, expected_distance = brute_force(lon, lat, 10)
    np.testing.assert_array_equal(neighbour_index, expected_index)
    np.testing.assert_allclose(distance_m, expected_distance, rtol=1e-12)
    assert (np.sign(lon[neighbour_index]) != np.sign(lon)[:, None]).any()


def test_regular_grid_with_ties_matches_brute_force_distances():
    # A grid symmetric about the equator: every interior point has 2 or 4 equidistant
    # neighbours, so only distances (not ids) are determined.
    lon, lat = np.meshgrid(np.arange(-5.0, 5.5, 1.0), np.arange(-5.0, 5.5, 1.0))
    lon, lat = lon.ravel(), lat.ravel()
    for k in (1, 4, 8, 12):
        assert_valid_knn(lon, lat, k, *nearest_neighbours(lon, lat, k))


def test_exact_duplicates_never_return_the_point_itself():
    # Six copies of one point with k=2: the tree may list any copy first, or leave the
    # point out of its own result list; either way it must not count as its own neighbour.
    lon = np.array([10.0] * 6 + [10.001, 11.0])
    lat = np.array([50.0] * 6 + [50.0, 50.0])
    neighbour_index, distance_m = nearest_neighbours(lon, lat, 2)
    assert_valid_knn(lon, lat, 2, neighbour_index, distance_m)
    np.testing.assert_array_equal(distance_m[:6], 0.0)


def test_too_few_points_or_invalid_positions_raise():
    with pytest.raises(ValueError, match="at least 4"):
        nearest_neighbours([0, 1, 2], [0, 0, 0], 3)
    with pytest.raises(ValueError, match="point 1"):
        nearest_neighbours([0, 1, 2], [0, 91, 0], 1)
    with pytest.raises(ValueError, match="point 2"):
        nearest_neighbours([0, 1, np.nan], [0, 0, 0], 1)
    with pytest.raises(ValueError, match="at least 1"):
        nearest_neighbours([0, 1, 2], [0, 0, 0], 0)


# --- the table, the index and the trainer's arrays ------------------------------------------

def small_locations(count=40, seed=7):
    rng = np.random.default_rng(seed)
    lon, lat = rng.uniform(-0.01, 0.01, count), rng.uniform(51.49, 51.51, count)
    return make_locations([f"L{i:03d}" for i in range(count)], lon, lat)


def write_small_index(directory, locations):
    tiles = make_tiles(
        [{"tile_id": f"{lid}-s80", "location_id": lid, "platform": "satellite", "scale": 80,
          "epoch": "2020", "location": f"tiles/{lid}.tif"} for lid in locations["location_id"]],
        [box(x - 1e-4, y - 1e-4, x + 1e-4, y + 1e-4)
         for x, y in zip(locations["lon"], locations["lat"])],
    )
    write_index(directory, locations, tiles, {"source": "test"})


def test_neighbour_table_rows_are_the_brute_force_sets():
    locations = small_locations()
    table = neighbour_table(locations, 5)
    expected_index, expected_distance = brute_force(locations["lon"], locations["lat"], 5)
    ids = locations["location_id"].to_numpy()
    assert list(table.columns) == ["location_id", "rank", "neighbour_id", "distance_m"]
    for row, location_id in enumerate(ids):
        rows = table[table["location_id"] == location_id]
        assert list(rows["rank"]) == [1, 2, 3, 4, 5]
        assert list(rows["neighbour_id"]) == list(ids[expected_index[row]])
        np.testing.assert_allclose(rows["distance_m"], expected_distance[row], rtol=1e-12)


def test_neighbour_table_errors_name_the_source_and_the_location():
    locations = small_locations(count=4)
    with pytest.raises(InputError, match=r"idx\.gpkg: has 4 location\(s\); k=4 needs at least 5"):
        neighbour_table(locations, 4, source="idx.gpkg")
    bad = locations.copy()
    bad.loc[2, "lat"] = 95.0
    with pytest.raises(InputError, match="location 'L002' has no valid position"):
        neighbour_table(bad, 2, source="idx.gpkg")
    twice = locations.copy()
    twice.loc[3, "location_id"] = "L001"
    with pytest.raises(InputError, match="'L001' occurs more than once"):
        neighbour_table(twice, 2, source="idx.gpkg")


def test_compute_neighbours_stores_table_and_k_and_keeps_the_rest(tmp_path):
    locations = small_locations()
    write_small_index(tmp_path, locations)
    compute_neighbours(tmp_path, 3)
    index = read_index(tmp_path)
    assert index.meta["neighbours_k"] == 3 and index.meta["source"] == "test"
    assert index.meta["neighbours_earth_radius_m"] == EARTH_RADIUS_M
    assert len(index.tiles) == len(locations)
    neighbour_index, neighbour_distance_m = neighbour_tensors(index)
    expected_index, expected_distance = brute_force(locations["lon"], locations["lat"], 3)
    np.testing.assert_array_equal(neighbour_index, expected_index)
    np.testing.assert_allclose(neighbour_distance_m, expected_distance, rtol=1e-12)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["index.gpkg"]


def test_neighbour_tensors_follow_location_rows_whatever_the_table_order(tmp_path):
    locations = small_locations()
    write_small_index(tmp_path, locations)
    compute_neighbours(tmp_path, 4)
    index = read_index(tmp_path)
    expected = neighbour_tensors(index)
    index.neighbours = index.neighbours.sample(frac=1.0, random_state=0)
    reordered = index.locations.iloc[::-1].reset_index(drop=True)
    index.locations = reordered
    neighbour_index, neighbour_distance_m = neighbour_tensors(index)
    back = len(reordered) - 1 - np.arange(len(reordered))  # row r now holds old row n-1-r
    np.testing.assert_array_equal(back[neighbour_index], expected[0][back])
    np.testing.assert_array_equal(neighbour_distance_m, expected[1][back])


def test_neighbour_tensors_refuse_missing_stale_or_incomplete_tables(tmp_path):
    locations = small_locations()
    write_small_index(tmp_path, locations)
    with pytest.raises(InputError, match="has no neighbours"):
        neighbour_tensors(read_index(tmp_path))
    compute_neighbours(tmp_path, 2)
    kept = read_index(tmp_path).tiles
    kept = kept[kept["location_id"] != locations["location_id"].iloc[0]]
    update_index(tmp_path, locations=locations.iloc[1:], tiles=kept)  # a location, with its tiles
    with pytest.raises(InputError, match="stale"):
        neighbour_tensors(read_index(tmp_path))
    index = read_index(tmp_path)
    index.locations = locations
    index.neighbours = index.neighbours.iloc[1:]
    with pytest.raises(InputError, match="ranks 1..2 exactly once"):
        neighbour_tensors(index)


def test_neighbour_table_columns_survive_the_geopackage(tmp_path):
    locations = small_locations()
    write_small_index(tmp_path, locations)
    sets = compute_neighbours(tmp_path, 2)
    stored = read_index(tmp_path).neighbours
    table = neighbour_table(locations, 2)
    pd.testing.assert_frame_equal(stored.reset_index(drop=True), table, check_dtype=False)
    # What compute_neighbours returns is the stored form: one row per location.
    assert list(sets.columns) == ["location_id", "neighbour_id_1", "neighbour_id_2",
                                  "distance_m_1", "distance_m_2"]
    assert list(sets["neighbour_id_2"]) == list(table.loc[table["rank"] == 2, "neighbour_id"])
    np.testing.assert_array_equal(sets["distance_m_1"],
                                  table.loc[table["rank"] == 1, "distance_m"])
