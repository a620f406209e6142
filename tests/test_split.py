"""Spatial-block splits: buffer and overlap checked by brute force over all location pairs."""

from __future__ import annotations

from itertools import product

import numpy as np
import pyproj
import pytest
import shapely
from click.testing import CliRunner

from geotiles.cli import main
from geotiles.errors import InputError
from geotiles.geodesy import haversine_m
from geotiles.index import make_locations, make_tiles, read_index, write_index
from geotiles.photos import ground_rectangle
from geotiles.split import assign_split

GEOD = pyproj.Geod(ellps="WGS84")
LON0, LAT0 = 11.0, 48.0
TO_LOCAL = pyproj.Transformer.from_crs(
    "EPSG:4326", f"+proj=aeqd +lat_0={LAT0} +lon_0={LON0} +ellps=WGS84", always_xy=True
)


def grid(n=15, spacing_m=20.0, side_m=30.0):
    """Locations on an n x n grid with square satellite footprints, as `geotiles cut` makes."""
    east, north = (a.ravel() * spacing_m for a in np.meshgrid(np.arange(n), np.arange(n)))
    lon, lat, _ = GEOD.fwd(np.full(east.size, LON0), np.full(east.size, LAT0),
                           np.degrees(np.arctan2(east, north)), np.hypot(east, north))
    ids = [f"g{i:04d}" for i in range(east.size)]
    records = [{"tile_id": f"{i}-sat", "location_id": i, "platform": "satellite",
                "scale": int(side_m), "lon": x, "lat": y} for i, x, y in zip(ids, lon, lat)]
    tiles = make_tiles(records, [ground_rectangle(x, y, side_m, side_m) for x, y in zip(lon, lat)])
    return make_locations(ids, lon, lat), tiles


def local_metres(geometry):
    """The geometry in an azimuthal equidistant projection of its own (not the library's UTM)."""
    return shapely.transform(geometry, lambda xy: np.column_stack(TO_LOCAL.transform(*xy.T)))


def brute_force_overlap(locations, tiles, labels):
    prints = dict(zip(tiles.location_id, (local_metres(g) for g in tiles.geometry)))
    ids = locations.location_id.to_numpy()
    test = [prints[i] for i in ids[labels == "test"]]
    train = [prints[i] for i in ids[labels == "train"]]
    pairs = sum(a.intersection(b).area > 1e-6 for a, b in product(test, train))
    area = shapely.union_all(test).intersection(shapely.union_all(train)).area
    return pairs, area


def centre_gaps(locations, labels, label):
    """Distance from each location with ``label`` to its nearest test centre (haversine)."""
    test = locations[labels == "test"]
    chosen = locations[labels == label]
    return np.array([
        haversine_m(x, y, test.lon.to_numpy(), test.lat.to_numpy()).min()
        for x, y in zip(chosen.lon, chosen.lat)
    ])


def test_buffer_wide_enough_leaves_no_overlap():
    locations, tiles = grid()
    labels, report = assign_split(locations, tiles, test_fraction=0.25, buffer_m=50, seed=3)
    assert set(labels) == {"train", "test", "buffer"}
    assert (centre_gaps(locations, labels, "train") >= 50).all()
    assert (centre_gaps(locations, labels, "buffer") < 50).all()
    assert brute_force_overlap(locations, tiles, labels) == (0, 0.0)
    assert (report.overlap_pairs, report.overlap_area_m2) == (0, 0.0)
    # 30 m squares reach 15 * sqrt(2) m from their centre: centres 42.4 m apart cannot overlap
    assert report.buffer_for_no_overlap_m == pytest.approx(30 * np.sqrt(2), rel=2e-3)
    assert (report.train, report.test, report.buffer) == tuple(
        int((labels == k).sum()) for k in ("train", "test", "buffer")
    )
    # whole blocks of about 56 m (a fifth of 280 m) hold at most 9 of the 225 locations
    assert abs(report.test_fraction - 0.25) <= 9 / 225 / 2 + 1e-9


def test_narrow_buffer_reports_the_overlap_that_remains():
    locations, tiles = grid()
    labels, report = assign_split(locations, tiles, test_fraction=0.3, buffer_m=10, seed=1)
    pairs, area = brute_force_overlap(locations, tiles, labels)
    assert pairs > 0
    assert report.overlap_pairs == pairs
    assert report.overlap_area_m2 == pytest.approx(area, rel=2e-3)
    test_area = shapely.union_all(
        [local_metres(g) for g in tiles.geometry[labels == "test"]]
    ).area
    assert report.overlap_share == pytest.approx(area / test_area, rel=2e-3)


def test_same_seed_same_split_other_seeds_differ():
    locations, tiles = grid(n=10)
    first, _ = assign_split(locations, tiles, test_fraction=0.3, buffer_m=25, seed=7)
    again, _ = assign_split(locations, tiles, test_fraction=0.3, buffer_m=25, seed=7)
    assert (first == again).all()
    others = [assign_split(locations, tiles, test_fraction=0.3, buffer_m=25, seed=s)[0]
              for s in range(3)]
    assert any((other != first).any() for other in others)


def write_grid(directory, **kwargs):
    locations, tiles = grid(**kwargs)
    directory.mkdir()
    write_index(directory, locations, tiles, {"source": "test"})
    return directory


def test_cli_writes_the_split_and_refuses_to_redo_it_silently(tmp_path):
    dataset = write_grid(tmp_path / "ds")
    runner = CliRunner()
    args = ["split", str(dataset), "--test-fraction", "0.2", "--buffer", "50", "--seed", "2"]
    result = runner.invoke(main, args)
    assert result.exit_code == 0, result.output
    assert "no test footprint overlaps" in result.output
    index = read_index(dataset)
    expected, _ = assign_split(index.locations, index.tiles, test_fraction=0.2, buffer_m=50, seed=2)
    assert (index.locations.split.to_numpy() == expected).all()
    assert index.meta["split"]["buffer_m"] == 50 and index.meta["source"] == "test"

    again = runner.invoke(main, args)
    assert again.exit_code == 1 and "--overwrite" in again.output
    narrow = runner.invoke(main, [*args[:5], "5", "--overwrite"])
    assert narrow.exit_code == 0, narrow.output
    assert "still overlap" in narrow.output and "42.4 m leaves none" in narrow.output


def test_region_too_small_for_the_buffer_is_a_clear_error(tmp_path):
    dataset = write_grid(tmp_path / "ds", n=3)
    result = CliRunner().invoke(
        main, ["split", str(dataset), "--test-fraction", "0.3", "--buffer", "500", "--block", "20"]
    )
    assert result.exit_code == 1
    assert "index.gpkg" in result.output and "too small for a 500 m buffer" in result.output
    # the 3 x 3 grid spans 40 m each way: no location is more than 40 * sqrt(2) m from a test one
    largest = float(result.output.split("leaves one is ")[1].split(" m")[0])
    assert 20 <= largest <= 40 * np.sqrt(2) + 0.1
    assert (read_index(dataset).locations.split == "").all()  # index untouched


def test_one_block_cannot_be_split(tmp_path):
    dataset = write_grid(tmp_path / "ds", n=3)
    result = CliRunner().invoke(
        main, ["split", str(dataset), "--test-fraction", "0.3", "--buffer", "0", "--block", "1000"]
    )
    assert result.exit_code == 1 and "one 1000 m block" in result.output


def test_default_blocks_are_a_fifth_of_the_region_but_not_narrower_than_the_buffer():
    locations, tiles = grid()  # 280 m across
    _, report = assign_split(locations, tiles, test_fraction=0.3, buffer_m=20)
    # UTM grid north is ~1.5 degrees off true north here, widening the extent by up to 3 %
    assert 280 / 5 <= report.block_m <= 280 / 5 * 1.03
    _, report = assign_split(locations, tiles, test_fraction=0.3, buffer_m=100)
    assert report.block_m == 100


def nearest_haversine(locations, labels, label, other):
    """Distance from each ``label`` location to its nearest ``other`` location, brute force."""
    targets = locations[labels == other]
    return np.array([haversine_m(x, y, targets.lon.to_numpy(), targets.lat.to_numpy()).min()
                     for x, y in zip(locations[labels == label].lon,
                                     locations[labels == label].lat)])


def test_validation_blocks_keep_the_buffer_from_test_and_from_train():
    locations, tiles = grid(n=20)
    plain, _ = assign_split(locations, tiles, test_fraction=0.25, buffer_m=45.0, seed=2)
    labels, report = assign_split(locations, tiles, test_fraction=0.25, buffer_m=45.0, seed=2,
                                  val_fraction=0.15)
    assert set(labels) == {"train", "test", "buffer", "val"}
    assert report.val == (labels == "val").sum() > 0
    assert report.train == (labels == "train").sum() > 0
    assert np.array_equal(labels == "test", plain == "test")  # the test split is unchanged
    # Planar UTM distances decide the split; haversine agrees with them to well under a metre.
    tolerance = 0.05
    assert nearest_haversine(locations, labels, "val", "test").min() >= 45.0 - tolerance
    assert nearest_haversine(locations, labels, "val", "train").min() >= 45.0 - tolerance
    assert nearest_haversine(locations, labels, "train", "test").min() >= 45.0 - tolerance
    # Only locations within the buffer of test or val were set aside.
    near = np.minimum(nearest_haversine(locations, labels, "buffer", "test"),
                      nearest_haversine(locations, labels, "buffer", "val"))
    assert near.max() < 45.0 + tolerance


def test_validation_that_leaves_no_training_location_is_a_clear_error():
    locations, tiles = grid(n=6)
    with pytest.raises(InputError, match="too small for validation blocks"):
        assign_split(locations, tiles, test_fraction=0.3, buffer_m=50.0, seed=0,
                     val_fraction=0.3)
