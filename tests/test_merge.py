"""`geotiles merge`: several regions as one index. Ids unique, each region's neighbour sets its
own (checked against a brute-force haversine kNN inside each region, with the regions laid on
the same ground so that a joint kNN would cross them), images shared not copied, and what one
training cannot mix refused in one line with nothing written."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from g2cl.train.config import TrainConfig
from g2cl.train.sampler import location_clusters
from g2cl.train.trainer import train
from geotiles.cli import main
from geotiles.geodesy import haversine_m
from geotiles.index import read_index, update_index
from geotiles.merge import merge_indexes, region_of
from geotiles.neighbours import neighbour_tensors
from tests.test_data import make_dataset

SPLITS = {0: "test", 1: "test", 2: "buffer"}

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def regions(tmp_path_factory):
    root = tmp_path_factory.mktemp("regions")
    # The same ids and positions in both: only the merge's naming keeps them apart.
    return (make_dataset(root / "north" / "data", splits=SPLITS, seed=1),
            make_dataset(root / "south", splits=SPLITS, seed=2, epochs=("2018", "2021")))


def brute_force_neighbours(lon, lat, k):
    distances = np.array([[haversine_m(a, b, c, d) for c, d in zip(lon, lat)]
                          for a, b in zip(lon, lat)])
    np.fill_diagonal(distances, np.inf)
    return np.sort(distances, axis=1)[:, :k]


def test_merged_index_keeps_each_regions_locations_tiles_and_neighbours(tmp_path, regions):
    out = tmp_path / "both"
    report = merge_indexes(list(regions), out)
    assert [r["name"] for r in report.regions] == ["north", "south"]  # RUN/data -> RUN's name
    merged = read_index(out)
    sources = [read_index(path) for path in regions]
    assert len(merged.locations) == sum(len(s.locations) for s in sources)
    assert merged.locations["location_id"].is_unique and merged.tiles["tile_id"].is_unique
    assert set(merged.locations["location_id"][:3]) == {"north:L000", "north:L001", "north:L002"}
    region = region_of(merged.locations["location_id"]).to_numpy()
    rows, distances = neighbour_tensors(merged)
    assert (region[rows] == region[:, None]).all()  # no neighbour set crosses regions
    for name, source in zip(("north", "south"), sources):
        mine = region == name
        expected = brute_force_neighbours(source.locations["lon"], source.locations["lat"], 4)
        assert np.allclose(np.sort(distances[mine], axis=1), expected, rtol=1e-6)
        kept = merged.locations[mine]
        assert list(kept["split"]) == list(source.locations["split"])
        tiles = merged.tiles[region_of(merged.tiles["location_id"]) == name]
        for merged_path, source_path in zip(tiles["location"], source.tiles["location"]):
            assert merged.image_path(merged_path).read_bytes() == \
                source.image_path(source_path).read_bytes()
    assert set(merged.tiles["epoch"]) == {"north:2020", "south:2018", "south:2021"}


def test_a_training_on_the_merged_index_runs_and_its_clusters_stay_in_a_region(tmp_path, regions):
    out = tmp_path / "both"
    merge_indexes(list(regions), out, names=["a", "b"])
    config = TrainConfig(index=str(out), backbone="mobilenet_v2", weights="random",
                         image_size=32, batch_size=16, epochs=1, cluster_size=4, device="cpu",
                         warmup_epochs=0.5, lr=1e-3, workers=1)
    result = train(config, tmp_path / "run")
    assert np.isfinite(result.history[-1]["loss_total"])
    # Each region has 17 training locations; one epoch's batches of 8 hold both regions' ids.
    clusters = location_clusters(np.arange(40), neighbour_tensors(read_index(out))[0],
                                 cluster_size=4, rng=np.random.default_rng(0))
    assert all(len(set(c // 20)) == 1 for c in clusters)  # a cluster stays in its region


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_cli_merges_and_names_the_regions(tmp_path, regions):
    result = run("merge", *regions, "--names", "n,s", "--out", tmp_path / "m")
    assert result.exit_code == 0, result.output
    assert "n: 20 locations" in result.output and "s: 20 locations" in result.output
    assert set(region_of(read_index(tmp_path / "m").locations["location_id"])) == {"n", "s"}


def test_what_one_training_cannot_mix_is_refused_in_one_line(tmp_path, regions):
    other_k = make_dataset(tmp_path / "k3", splits=SPLITS, neighbours_k=3)
    cases = [
        ((regions[0], other_k), [], "has 3 neighbours per location"),
        ((regions[0], regions[0]), ["--names", "x,x"], "would both be the region 'x'"),
        ((regions[0], regions[1]), ["--names", "x"], "1 region names for 2 datasets"),
        ((regions[0], regions[1]), ["--names", "a,b/c"], "region name 'b/c'"),
        ((regions[0],), [], "at least two datasets"),
    ]
    for number, (sources, extra, problem) in enumerate(cases):
        out = tmp_path / f"out{number}"
        result = run("merge", *sources, *extra, "--out", out)
        assert result.exit_code == 1, result.output
        assert problem in result.output and len(result.output.strip().splitlines()) == 1
        assert not out.exists()


def test_a_denseuav_import_or_another_tools_index_is_refused(tmp_path, regions):
    denseuav = make_dataset(tmp_path / "dense", splits=SPLITS)
    update_index(denseuav, meta={"source": "DenseUAV", "made_by": "test"})
    result = run("merge", regions[0], denseuav, "--out", tmp_path / "m1")
    assert result.exit_code == 1 and "is a DenseUAV import" in result.output
    other = make_dataset(tmp_path / "other", splits=SPLITS)
    update_index(other, meta={"made_by": "geotiles cut"})
    result = run("merge", regions[0], other, "--out", tmp_path / "m2")
    assert result.exit_code == 1 and "their scales mean different things" in result.output
    assert not (tmp_path / "m1").exists() and not (tmp_path / "m2").exists()


def test_a_map_in_parts_a_continent_apart_gets_a_lattice_per_part():
    from g2cl.position.unmapped import map_parts, unmapped_points

    def grid(lon0, lat0, holes):
        step = 20 / 111_320  # about 20 m
        lon, lat = np.meshgrid(lon0 + step * np.arange(6), lat0 + step * np.arange(5))
        keep = np.ones(lon.size, bool)
        keep[holes] = False
        return lon.ravel()[keep], lat.ravel()[keep]

    nepal, dakota = grid(85.52, 27.63, [13, 14]), grid(-99.15, 47.02, [7])
    lon, lat = (np.concatenate(pair) for pair in zip(nepal, dakota))
    assert list(map_parts(lon, lat, 200.0)) == [0] * len(nepal[0]) + [1] * len(dakota[0])
    # One bounding box over both would hold ~10^11 lattice points; per part, each part's own.
    both = unmapped_points(lon, lat, 20.0, 2.0)
    alone = [unmapped_points(*part, 20.0, 2.0) for part in (nepal, dakota)]
    assert np.allclose(both[0], np.concatenate([a[0] for a in alone]))
    assert np.allclose(both[1], np.concatenate([a[1] for a in alone]))
    assert len(alone[0][0]) > 2  # the holes and the margin
