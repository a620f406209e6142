"""The GeoPackage index: round trips, partial updates, atomicity, clear errors."""

from __future__ import annotations

import geopandas as gpd
import numpy as np
import pandas as pd
import pyogrio
import pytest
from shapely.geometry import box

from geotiles.errors import InputError
from geotiles.index import (
    make_locations,
    make_tiles,
    read_index,
    update_index,
    write_index,
)


def _index(directory):
    locations = make_locations(["a", "b"], [10.0, 10.001], [50.0, 50.0])
    tiles = make_tiles(
        [{"tile_id": "a_s0", "location_id": "a", "platform": "satellite", "scale": 0, "epoch": "2020-01-01",
          "gsd_m": 0.5, "lon": 10.0, "lat": 50.0, "location": "satellite/a.jpg"},
         {"tile_id": "a_uav", "location_id": "a", "platform": "uav", "altitude_m": 80.0,
          "heading_deg": 12.5, "lon": 10.00001, "lat": 50.0, "location": "uav/a.jpg", "offset_m": 0.7}],
        [box(9.9, 49.9, 10.1, 50.1), box(9.95, 49.95, 10.05, 50.05)],
    )
    write_index(directory, locations, tiles, {"made_by": "test", "grid": {"rows": 1}})


def test_round_trip_keeps_types_and_extra_columns(tmp_path):
    _index(tmp_path)
    index = read_index(tmp_path)
    assert list(index.locations.location_id) == ["a", "b"] and index.locations.crs == "EPSG:4326"
    sat, uav = index.satellite().iloc[0], index.uav().iloc[0]
    assert sat.scale == 0 and pd.isna(uav.scale) and uav.altitude_m == 80.0
    assert uav.offset_m == pytest.approx(0.7)
    assert index.meta == {"made_by": "test", "grid": {"rows": 1}}
    assert index.image_path("satellite/a.jpg") == (tmp_path / "satellite" / "a.jpg").resolve()
    assert index.neighbours is None


def test_write_index_makes_its_folder(tmp_path):
    _index(tmp_path / "new" / "dataset")
    assert list(read_index(tmp_path / "new" / "dataset").locations.location_id) == ["a", "b"]


def test_update_replaces_only_the_given_layers(tmp_path):
    _index(tmp_path)
    neighbours = pd.DataFrame({"location_id": ["a", "b"], "rank": [1, 1], "neighbour_id": ["b", "a"],
                               "distance_m": [71.7, 71.7]})
    update_index(tmp_path, neighbours=neighbours, meta={"neighbours_k": 1})
    index = read_index(tmp_path)
    assert list(index.neighbours.neighbour_id) == ["b", "a"]
    assert index.meta["neighbours_k"] == 1 and index.meta["made_by"] == "test"
    assert len(index.tiles) == 2
    update_index(tmp_path, neighbours=neighbours.iloc[:1])
    assert len(read_index(tmp_path).neighbours) == 1


def test_a_failed_update_leaves_the_old_index(tmp_path, monkeypatch):
    _index(tmp_path)
    before = (tmp_path / "index.gpkg").read_bytes()

    def broken(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(pyogrio, "write_dataframe", broken)
    with pytest.raises(RuntimeError):
        update_index(tmp_path, meta={"x": 1})
    assert (tmp_path / "index.gpkg").read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["index.gpkg"]


def test_missing_and_broken_indexes_are_reported(tmp_path):
    with pytest.raises(InputError, match="no index here"):
        read_index(tmp_path)
    (tmp_path / "index.gpkg").write_text("garbage")
    with pytest.raises(InputError, match="not a readable GeoPackage"):
        read_index(tmp_path)


def _neighbour_table(ids, k, seed=0):
    """A long neighbour table, location-major with ranks in order, as neighbour_table makes."""
    rng = np.random.default_rng(seed)
    return pd.DataFrame({
        "location_id": np.repeat(ids, k), "rank": np.tile(np.arange(1, k + 1), len(ids)),
        "neighbour_id": rng.choice(ids, len(ids) * k), "distance_m": rng.random(len(ids) * k),
    })


def test_neighbours_read_back_as_the_table_of_the_old_layout(tmp_path):
    """One row per location on disk, a view for GDAL; an index written the old way (a plain
    table of one row per neighbour) reads the same and is converted by its next update."""
    ids = np.array([f"L{i:02d}" for i in range(30)])
    locations = make_locations(ids, np.linspace(10, 10.01, 30), np.full(30, 50.0))
    tiles = make_tiles([{"tile_id": f"{i}_s0", "location_id": i, "platform": "satellite",
                         "location": f"satellite/{i}.jpg"} for i in ids],
                       [box(10, 50, 10.001, 50.001)] * 30)
    table = _neighbour_table(ids, 4)
    (tmp_path / "old").mkdir()
    (tmp_path / "new").mkdir()
    write_index(tmp_path / "old", locations, tiles, {})
    pyogrio.write_dataframe(table, tmp_path / "old" / "index.gpkg", layer="neighbours",
                            driver="GPKG")  # what write_index did before
    write_index(tmp_path / "new", locations, tiles, {}, neighbours=table)
    new_path = tmp_path / "new" / "index.gpkg"
    assert {name for name, _ in pyogrio.list_layers(new_path)} == {
        "locations", "tiles", "metadata", "neighbours", "neighbour_sets"}
    for reader in (lambda: read_index(tmp_path / "old").neighbours,
                   lambda: read_index(tmp_path / "new").neighbours,
                   lambda: gpd.read_file(new_path, layer="neighbours")):
        pd.testing.assert_frame_equal(reader(), table, check_dtype=False)
    sets = pyogrio.read_dataframe(new_path, layer="neighbour_sets")
    assert list(sets["neighbour_id_3"]) == list(table.loc[table["rank"] == 3, "neighbour_id"])

    update_index(tmp_path / "old", neighbours=table.iloc[:40])  # 10 locations, on the old file
    old_path = tmp_path / "old" / "index.gpkg"
    assert sorted(name for name, _ in pyogrio.list_layers(old_path)).count("neighbours") == 1
    pd.testing.assert_frame_equal(gpd.read_file(old_path, layer="neighbours"), table.iloc[:40],
                                  check_dtype=False)
    assert len(read_index(tmp_path / "old").tiles) == 30


def test_any_row_order_and_incomplete_sets_are_stored_and_duplicates_refused(tmp_path):
    _index(tmp_path)
    ids = np.array(["a", "b", "c", "d"])
    table = _neighbour_table(ids, 3).drop(index=[4, 11])  # b lacks rank 2, d rank 3
    update_index(tmp_path, neighbours=table.sample(frac=1.0, random_state=1))
    stored = read_index(tmp_path).neighbours.sort_values(["location_id", "rank"])
    pd.testing.assert_frame_equal(stored.reset_index(drop=True), table.reset_index(drop=True),
                                  check_dtype=False)
    with pytest.raises(ValueError, match="location 'a' has neighbour rank 2 more than once"):
        update_index(tmp_path, neighbours=pd.concat([table, table.iloc[[1]]]))
