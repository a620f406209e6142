"""The GeoParquet copy beside index.gpkg: same frames as the GeoPackage, used only when it
matches the GeoPackage, and never trusted after another writer, an edit or a crash."""

from __future__ import annotations

import os
import shutil

import geopandas as gpd
import numpy as np
import pandas as pd
import pyogrio
import pytest
from geopandas.testing import assert_geodataframe_equal
from shapely.geometry import Point, box

import geotiles.index as index_module
from geotiles.index import (
    make_locations,
    make_tiles,
    read_index,
    update_index,
    write_index,
)
from geotiles.index.read import _stored_meta
from geotiles.index_parquet import copy_folder, matching_copies

LAYERS = {"locations", "tiles"}  # the layers copied (neighbour_sets is not)


def _layers(count=12, seed=0):
    """Locations, tiles of both platforms (nulls, an extra column) and neighbour sets with
    some ranks missing, in a shuffled row order."""
    rng = np.random.default_rng(seed)
    ids = np.array([f"L{i:02d}" for i in range(count)])
    lon, lat = 10 + rng.random(count) / 100, 50 + rng.random(count) / 100
    locations = make_locations(ids, lon, lat, split=rng.choice(["train", "test", ""], count))
    records, footprints = [], []
    for i, name in enumerate(ids):
        records.append({"tile_id": f"{name}_s0", "location_id": name, "platform": "satellite",
                        "scale": 0, "epoch": "2020", "gsd_m": 0.5, "lon": lon[i], "lat": lat[i],
                        "location": f"satellite/{name}.jpg", "offset_m": np.nan})
        footprints.append(box(lon[i] - 1e-4, lat[i] - 1e-4, lon[i] + 1e-4, lat[i] + 1e-4))
        if i % 3 == 0:
            records.append({"tile_id": f"{name}_uav", "location_id": name, "platform": "uav",
                            "altitude_m": 80.0, "heading_deg": 12.5, "lon": lon[i], "lat": lat[i],
                            "location": f"uav/{name}.jpg", "sequence_id": "f1", "frame": i,
                            "time_s": 0.5 * i, "offset_m": 0.7})
            footprints.append(box(lon[i] - 5e-5, lat[i] - 5e-5, lon[i] + 5e-5, lat[i] + 5e-5))
    tiles = make_tiles(records, footprints)
    k = 3
    neighbours = pd.DataFrame({
        "location_id": np.repeat(ids, k), "rank": np.tile(np.arange(1, k + 1), count),
        "neighbour_id": rng.choice(ids, count * k), "distance_m": rng.random(count * k) * 100,
    }).drop(index=[4, 11])  # two sets lack a rank
    return locations, tiles, neighbours


def _folders(root, *names):
    for name in names:
        (root / name).mkdir()


def _assert_same(one, two):
    for name in ("locations", "tiles"):
        a, b = getattr(one, name), getattr(two, name)
        assert type(a) is type(b)
        if isinstance(a, gpd.GeoDataFrame):
            assert a.crs == b.crs == "EPSG:4326"
            assert_geodataframe_equal(a, b, check_less_precise=False)
        else:
            pd.testing.assert_frame_equal(a, b)
    pd.testing.assert_frame_equal(one.neighbours, two.neighbours)
    assert one.meta == two.meta


def _spy_gpkg_reads(monkeypatch):
    """The layers that read_index takes from the GeoPackage rather than from the copy."""
    read = []
    real = index_module.read._read_layer

    def spy(path, name, spatial):
        read.append(name)
        return real(path, name, spatial)

    monkeypatch.setattr(index_module.read, "_read_layer", spy)
    return read


def test_the_copy_reads_as_the_geopackage_and_is_valid_geoparquet(tmp_path, monkeypatch):
    locations, tiles, neighbours = _layers()
    _folders(tmp_path, "plain", "copy")
    write_index(tmp_path / "plain", locations, tiles, {"made_by": "test"}, neighbours=neighbours)
    assert not copy_folder(tmp_path / "plain" / "index.gpkg").exists()  # small: no copy by default
    write_index(tmp_path / "copy", locations, tiles, {"made_by": "test"}, neighbours=neighbours,
                parquet=True)
    gpkg = tmp_path / "copy" / "index.gpkg"
    assert set(matching_copies(gpkg, _stored_meta(gpkg)["parquet_copy"])) == LAYERS

    plain = read_index(tmp_path / "plain")
    from_gpkg = _spy_gpkg_reads(monkeypatch)
    copied = read_index(tmp_path / "copy")
    assert from_gpkg == ["metadata"]  # every bulk layer came from the copy
    _assert_same(copied, plain)
    # The expansion in Arrow gives what GDAL reads through the `neighbours` SQL view.
    view = pyogrio.read_dataframe(gpkg, layer="neighbours")
    pd.testing.assert_frame_equal(copied.neighbours, view, check_dtype=False)
    pd.testing.assert_frame_equal(copied.neighbours.sort_values(["location_id", "rank"])
                                  .reset_index(drop=True),
                                  neighbours.sort_values(["location_id", "rank"])
                                  .reset_index(drop=True), check_dtype=False)
    _assert_same(read_index(tmp_path / "copy", geometry=False),
                 read_index(tmp_path / "plain", geometry=False))
    bare = read_index(tmp_path / "copy", geometry=False, neighbours=False)
    pd.testing.assert_frame_equal(bare.tiles, pd.DataFrame(plain.tiles.drop(columns="geometry")))
    assert bare.neighbours is None

    # Any GeoParquet reader: geopandas finds the CRS and the same footprints.
    for name in ("locations", "tiles"):
        frame = gpd.read_parquet(copy_folder(gpkg) / f"{name}.parquet")
        assert frame.crs == "EPSG:4326"
        assert frame.geometry.geom_equals_exact(getattr(plain, name).geometry, 0).all()
    assert not (copy_folder(gpkg) / "neighbour_sets.parquet").exists()


def test_an_older_indexs_neighbour_copy_is_read_then_dropped_by_the_next_update(tmp_path,
                                                                                monkeypatch):
    """Indexes written before 2026-12-21 copied neighbour_sets too; they read as they are."""
    import geotiles.index_parquet as parquet_module

    locations, tiles, neighbours = _layers()
    _folders(tmp_path, "old", "plain")
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(index_module.write, "COPIED", parquet_module.LAYERS)  # the older writer
        write_index(tmp_path / "old", locations, tiles, {}, neighbours=neighbours, parquet=True)
    gpkg = tmp_path / "old" / "index.gpkg"
    copy = copy_folder(gpkg) / "neighbour_sets.parquet"
    assert set(matching_copies(gpkg, _stored_meta(gpkg)["parquet_copy"])) == LAYERS | {
        "neighbour_sets"}
    pd.testing.assert_frame_equal(pd.read_parquet(copy),
                                  pyogrio.read_dataframe(gpkg, layer="neighbour_sets"),
                                  check_dtype=False)
    write_index(tmp_path / "plain", locations, tiles, {}, neighbours=neighbours)
    read_from_copy = []
    real = index_module.read.read_copy
    monkeypatch.setattr(index_module.read, "read_copy",
                        lambda path, layer, geometry: read_from_copy.append(layer)
                        or real(path, layer, geometry))
    _assert_same(read_index(tmp_path / "old"), read_index(tmp_path / "plain"))
    assert "neighbour_sets" in read_from_copy

    changed = neighbours.assign(distance_m=neighbours["distance_m"] + 1)
    update_index(tmp_path / "old", neighbours=changed)
    assert not copy.exists()
    assert set(matching_copies(gpkg, _stored_meta(gpkg)["parquet_copy"])) == LAYERS
    np.testing.assert_allclose(read_index(tmp_path / "old").neighbours["distance_m"],
                               read_index(tmp_path / "plain").neighbours["distance_m"] + 1)


def test_an_update_keeps_the_copies_of_untouched_layers(tmp_path, monkeypatch):
    locations, tiles, neighbours = _layers()
    write_index(tmp_path, locations, tiles, {"made_by": "test"}, parquet=True)
    gpkg = tmp_path / "index.gpkg"
    before = _stored_meta(gpkg)["parquet_copy"]
    update_index(tmp_path, neighbours=neighbours, meta={"k": 3})  # the copy is kept up
    split = locations.assign(split="train")
    update_index(tmp_path, locations=split)
    recorded = _stored_meta(gpkg)["parquet_copy"]
    assert set(matching_copies(gpkg, recorded)) == LAYERS
    assert recorded["tiles"] == before["tiles"] and recorded["locations"] != before["locations"]
    from_gpkg = _spy_gpkg_reads(monkeypatch)
    index = read_index(tmp_path)
    assert from_gpkg == ["metadata"]
    assert (index.locations["split"] == "train").all() and index.meta == {"made_by": "test", "k": 3}
    _folders(tmp_path, "plain")
    write_index(tmp_path / "plain", split, tiles, {"made_by": "test", "k": 3},
                neighbours=neighbours, parquet=False)
    _assert_same(index, read_index(tmp_path / "plain"))

    update_index(tmp_path, meta={"x": 1}, parquet=False)  # asked to drop the copy
    assert not copy_folder(gpkg).exists() and "parquet_copy" not in _stored_meta(gpkg)


def test_a_copy_that_does_not_match_the_geopackage_is_ignored(tmp_path, monkeypatch):
    locations, tiles, neighbours = _layers()
    other = _layers(count=15, seed=1)
    _folders(tmp_path, "other", "a", "b")
    write_index(tmp_path / "other", *other[:2], {"made_by": "other"}, neighbours=other[2])
    expected = read_index(tmp_path / "other")

    # Another writer replaced the GeoPackage (here: a file copied over it), copies left behind.
    write_index(tmp_path / "a", locations, tiles, {}, neighbours=neighbours, parquet=True)
    shutil.copyfile(tmp_path / "other" / "index.gpkg", tmp_path / "a" / "index.gpkg")
    _assert_same(read_index(tmp_path / "a"), expected)

    # The same writer's GeoPackage edited by GDAL (as QGIS or ogr2ogr -append do): the digests
    # still agree, the layer's last_change does not.
    write_index(tmp_path / "b", *other[:2], {"made_by": "other"}, neighbours=other[2],
                parquet=True)
    extra = make_tiles([{"tile_id": "new", "location_id": "L00", "platform": "uav",
                         "location": "uav/new.jpg"}], [Point(10, 50).buffer(1e-4)])
    pyogrio.write_dataframe(extra, tmp_path / "b" / "index.gpkg", layer="tiles", append=True)
    from_gpkg = _spy_gpkg_reads(monkeypatch)
    edited = read_index(tmp_path / "b")
    assert from_gpkg == ["metadata", "tiles"]  # only the edited layer is read from the GeoPackage
    assert list(edited.tiles["tile_id"]) == [*expected.tiles["tile_id"], "new"]
    pd.testing.assert_frame_equal(edited.locations, expected.locations)


def test_a_crash_between_the_copy_and_the_geopackage_leaves_a_consistent_index(tmp_path):
    locations, tiles, neighbours = _layers()
    write_index(tmp_path, locations, tiles, {}, neighbours=neighbours, parquet=True)
    gpkg = tmp_path / "index.gpkg"
    before = read_index(tmp_path)
    replace = os.replace

    def dies_before_the_geopackage(source, target):
        if os.fspath(target) == os.fspath(gpkg):
            raise KeyboardInterrupt  # the process stops after the copies' renames
        replace(source, target)

    changed = locations.assign(split="train")
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(os, "replace", dies_before_the_geopackage)
        with pytest.raises(KeyboardInterrupt):
            update_index(tmp_path, locations=changed)
    # The new locations copy is in place beside the old GeoPackage: it does not match.
    assert set(matching_copies(gpkg, _stored_meta(gpkg)["parquet_copy"])) == {"tiles"}
    _assert_same(read_index(tmp_path), before)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["index.gpkg", "index.parquet"]
    assert sorted(p.name for p in (tmp_path / "index.parquet").iterdir()) == [
        f"{name}.parquet" for name in sorted(LAYERS)]  # no temporary file left

    killed = tmp_path / "index.parquet" / ".tiles.x1y2z3w4.partial.parquet"  # a writer killed -9
    killed.write_bytes(b"half a file")
    update_index(tmp_path, locations=changed)  # the next update puts it right
    assert not killed.exists()
    assert set(matching_copies(gpkg, _stored_meta(gpkg)["parquet_copy"])) == LAYERS
    assert (read_index(tmp_path).locations["split"] == "train").all()


def test_index_writes_skip_syncs_and_leave_the_setting_as_it_was(tmp_path, monkeypatch):
    """The writes into the temporary file run with SQLite's syncs off; the caller's GDAL
    setting is back afterwards, also after a failed write."""
    locations, tiles, neighbours = _layers()
    seen = []
    real = pyogrio.write_arrow

    def spy(*args, **kwargs):
        seen.append(pyogrio.get_gdal_config_option(index_module.UNSYNCED_OPTION))
        return real(*args, **kwargs)

    monkeypatch.setattr(pyogrio, "write_arrow", spy)
    pyogrio.set_gdal_config_options({index_module.UNSYNCED_OPTION: "FULL"})
    try:
        write_index(tmp_path, locations, tiles, {}, parquet=True)
        update_index(tmp_path, neighbours=neighbours)
        assert seen == [False]  # the neighbour sets went through write_arrow, syncs off
        assert pyogrio.get_gdal_config_option(index_module.UNSYNCED_OPTION) == "FULL"
        with pytest.raises(ValueError):
            update_index(tmp_path, neighbours=neighbours.iloc[:0])  # an empty table
        assert pyogrio.get_gdal_config_option(index_module.UNSYNCED_OPTION) == "FULL"
    finally:
        pyogrio.set_gdal_config_options({index_module.UNSYNCED_OPTION: None})
    assert len(read_index(tmp_path).neighbours) == len(neighbours)
