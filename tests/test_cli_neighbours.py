"""`geotiles neighbours` and `geotiles info` through click, on small indexes made in code."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner
from shapely.geometry import box

from geotiles.cli import main
from geotiles.geodesy import haversine_m
from geotiles.index import make_locations, make_tiles, read_index, write_index

LON = np.array([0.0, 0.001, 0.003, 0.007, 0.015, 0.031])
LAT = np.full(6, 51.5)
IDS = [f"P{i}" for i in range(6)]


@pytest.fixture
def dataset(tmp_path):
    """Six locations on a parallel; 6 satellite tiles at two scales, 3 UAV views at two heights."""
    locations = make_locations(IDS, LON, LAT, split=["train"] * 4 + ["test", ""])
    records, footprints = [], []
    for lid, x, y in zip(IDS, LON, LAT):
        scale = 80 if lid in ("P0", "P1", "P2", "P3") else 100
        records.append({"tile_id": f"{lid}-sat", "location_id": lid, "platform": "satellite",
                        "scale": scale, "epoch": "2021", "location": f"sat/{lid}.tif"})
        footprints.append(box(x - 1e-4, y - 1e-4, x + 1e-4, y + 1e-4))
    for lid, altitude in (("P0", 80.0), ("P1", 80.0), ("P2", 100.0)):
        records.append({"tile_id": f"{lid}-uav", "location_id": lid, "platform": "uav",
                        "scale": 80, "epoch": "2022", "altitude_m": altitude,
                        "location": f"uav/{lid}.jpg"})
        footprints.append(box(-1e-4, 51.5 - 1e-4, 1e-4, 51.5 + 1e-4))
    write_index(tmp_path, locations, make_tiles(records, footprints),
                {"source": "fixture", "tile_size": 256})
    return tmp_path


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_neighbours_writes_the_hand_checkable_sets(dataset):
    result = run("neighbours", dataset, "--k", 2)
    assert result.exit_code == 0, result.output
    assert "6 locations, k=2" in result.output
    index = read_index(dataset)
    table = index.neighbours.set_index(["location_id", "rank"])
    # Gaps along the parallel double, 1, 2, 4, 8, 16 thousandths of a degree, so the order can
    # be read off the longitudes without ties: P3's nearest are P2 (4) then P1 (6), not P4 (8).
    expected = {"P0": ["P1", "P2"], "P1": ["P0", "P2"], "P2": ["P1", "P0"],
                "P3": ["P2", "P1"], "P4": ["P3", "P2"], "P5": ["P4", "P3"]}
    for lid, neighbours in expected.items():
        for rank, neighbour in enumerate(neighbours, start=1):
            row = table.loc[(lid, rank)]
            assert row["neighbour_id"] == neighbour
            i, j = IDS.index(lid), IDS.index(neighbour)
            assert row["distance_m"] == pytest.approx(
                float(haversine_m(LON[i], LAT[i], LON[j], LAT[j])), rel=1e-12)
    assert index.meta["neighbours_k"] == 2
    assert index.meta["source"] == "fixture" and len(index.tiles) == 9


def test_neighbours_rerun_replaces_the_table_and_quiet_prints_nothing(dataset):
    assert run("neighbours", dataset, "-k", 3).exit_code == 0
    result = run("neighbours", dataset, "--k", 1, "-q")
    assert result.exit_code == 0 and result.output == ""
    index = read_index(dataset)
    assert len(index.neighbours) == 6 and set(index.neighbours["rank"]) == {1}
    assert index.meta["neighbours_k"] == 1


def test_neighbours_k_too_large_fails_cleanly_and_leaves_the_index_alone(dataset):
    before = (dataset / "index.gpkg").read_bytes()
    result = run("neighbours", dataset, "--k", 6)
    assert result.exit_code == 1
    assert "has 6 location(s); k=6 needs at least 7" in result.output
    assert "Traceback" not in result.output
    assert (dataset / "index.gpkg").read_bytes() == before
    assert sorted(p.name for p in dataset.iterdir()) == ["index.gpkg"]


@pytest.mark.parametrize("k", ["0", "-3", "two"])
def test_neighbours_bad_k_is_one_line_and_exit_1(dataset, k):
    result = run("neighbours", dataset, "--k", k)
    assert result.exit_code == 1 and result.output.count("\n") == 1


def test_neighbours_without_k_is_a_usage_error(dataset):
    assert run("neighbours", dataset).exit_code == 2


@pytest.mark.parametrize("command", [["neighbours", "--k", "2"], ["info"]])
def test_missing_or_unreadable_index_is_exit_1_naming_it(tmp_path, command):
    result = run(command[0], tmp_path / "nowhere", *command[1:])
    assert result.exit_code == 1
    assert "nowhere/index.gpkg: no index here" in result.output
    (tmp_path / "index.gpkg").write_text("not a geopackage")
    result = run(command[0], tmp_path, *command[1:])
    assert result.exit_code == 1
    assert f"{tmp_path / 'index.gpkg'}: not a readable GeoPackage" in result.output
    assert "Traceback" not in result.output


def test_info_summarises_the_index(dataset):
    result = run("info", dataset)
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    assert "locations: 6" in lines
    assert "splits: (unassigned) 1, test 1, train 4" in lines
    assert "bounds: lon 0.000000 .. 0.031000, lat 51.500000 .. 51.500000" in lines
    assert "tiles: 9 (satellite 6, uav 3)" in lines
    assert "  satellite  scale 80  epoch 2021: 4" in lines
    assert "  satellite  scale 100  epoch 2021: 2" in lines
    assert "  uav  scale 80  epoch 2022  altitude 80 m: 2" in lines
    assert "  uav  scale 80  epoch 2022  altitude 100 m: 1" in lines
    assert "neighbours: none" in lines
    assert "metadata: source, tile_size" in lines


def test_info_reports_neighbour_k_and_distances(dataset):
    assert run("neighbours", dataset, "--k", 2, "-q").exit_code == 0
    lines = run("info", dataset).output.splitlines()
    nearest_of = [1, 0, 1, 2, 3, 4]
    nearest = haversine_m(LON, LAT, LON[nearest_of], LAT[nearest_of])
    assert "neighbours: k=2, 12 rows" in lines
    assert (f"  rank 1 distance_m: min {nearest.min():.2f}, median {np.median(nearest):.2f}, "
            f"mean {nearest.mean():.2f}, max {nearest.max():.2f}") in lines
    assert "metadata: neighbours_earth_radius_m, neighbours_k, source, tile_size" in lines
