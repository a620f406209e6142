"""Simulated flights: path geometry by hand, frames that follow it, determinism, splits, errors."""

from __future__ import annotations

import dataclasses

import geopandas as gpd
import numpy as np
import pyogrio
import pytest
from click.testing import CliRunner
from pyproj import Transformer

from geotiles.cli import main
from geotiles.errors import InputError
from geotiles.flight import FlightConfig, fly, lawnmower_path, random_path
from geotiles.geodesy import haversine_m
from geotiles.index import make_locations, make_tiles, read_index, write_index
from geotiles.photos import nearest_locations
from tests.test_simulate import NEUTRAL, UTM, X0, Y0, images_of, utm_ortho

SMALL = dict(width_px=64, height_px=48, hfov_deg=60.0, altitude_m=30.0, altitude_noise_m=1.0,
             legs=2, leg_length_m=60.0, leg_spacing_m=20.0, speed_m_s=5.0, frame_interval_s=2.0,
             appearance=NEUTRAL)


def grid_dataset(directory, spacing=20.0, size_m=300.0, test_below_x=150.0):
    """Locations every ``spacing`` m over the 300 m orthophoto; the west half is 'test'."""
    ticks = np.arange(spacing, size_m - spacing / 2, spacing)
    x, y = (a.ravel() for a in np.meshgrid(X0 + ticks, Y0 - ticks))
    lon, lat = Transformer.from_crs(UTM, "EPSG:4326", always_xy=True).transform(x, y)
    split = np.where(x - X0 < test_below_x, "test", "train")
    directory.mkdir()
    write_index(directory, make_locations([f"L{i}" for i in range(len(x))], lon, lat, split),
                make_tiles([], []), {})
    return directory


@pytest.fixture
def site(tmp_path):
    return utm_ortho(tmp_path / "ortho.tif", size_m=300.0, pixel_m=0.5), grid_dataset(tmp_path / "ds")


def test_lawnmower_path_by_hand():
    config = FlightConfig(**SMALL)
    points, course, leg = lawnmower_path(config, 90.0)  # first leg due east, then a step south
    east_leg = [(10.0 * k, 0.0) for k in range(7)]
    cross = [(60.0, -10.0), (60.0, -20.0)]
    west_leg = [(60.0 - 10.0 * k, -20.0) for k in range(1, 7)]
    assert points == pytest.approx(np.array(east_leg + cross + west_leg), abs=1e-9)
    # A point at a vertex belongs to the segment it starts, so the first turn's course is south.
    assert course.tolist() == pytest.approx([90.0] * 6 + [180.0] * 2 + [270.0] * 7)
    assert leg.tolist() == [0] * 6 + [-1] * 2 + [1] * 7  # the cross-over is no leg


def test_random_path_steps_at_the_speed_and_turns_smoothly():
    config = FlightConfig(**{**SMALL, "frames": 40}, pattern="random", turn_sigma_deg=5.0)
    points, course = random_path(config, np.random.default_rng(1), 30.0)
    steps = np.diff(points, axis=0)
    assert np.hypot(steps[:, 0], steps[:, 1]) == pytest.approx(np.full(39, 10.0))
    assert np.degrees(np.arctan2(steps[:, 0], steps[:, 1])) % 360 == pytest.approx(course[:-1])
    turns = (np.diff(course) + 180) % 360 - 180
    assert np.abs(turns).max() < 5 * 5.0 * np.sqrt(2.0)  # 5 sigma of one 2 s step


def flight_rows(directory):
    tiles = read_index(directory).tiles
    return tiles[tiles["sequence_id"] != ""].sort_values(["sequence_id", "frame"])


def test_frames_follow_the_survey_inside_the_test_split(site):
    ortho, dataset = site
    config = FlightConfig(**SMALL, flights=2, split="test", seed=4)
    report = fly(ortho, dataset, config)
    rows = flight_rows(dataset)
    assert report.frames == len(rows) == 2 * 15
    locations = read_index(dataset).locations
    for sequence_id, frames in rows.groupby("sequence_id"):
        assert frames["frame"].tolist() == list(range(15))
        assert frames["time_s"].tolist() == [2.0 * k for k in range(15)]
        lon, lat = frames["lon"].to_numpy(), frames["lat"].to_numpy()
        # 10 m between frames along the path, the heading a constant crab off the course.
        assert haversine_m(lon[:-1], lat[:-1], lon[1:], lat[1:]) == pytest.approx(10.0, abs=0.05)
        along_first_leg = np.degrees(np.arctan2(*_east_north(lon[:2], lat[:2]))) % 360
        crab = (frames["heading_deg"].iloc[0] - along_first_leg + 180) % 360 - 180
        assert abs(crab) <= 5.0 + 0.01
        assert np.abs(frames["altitude_m"] - 30.0).max() < 6.0
        nearest, distance = nearest_locations(locations, lon, lat)
        assert (locations["split"].iloc[nearest] == "test").all() and (distance <= 20.0).all()
        assert (frames["location_id"].to_numpy() == locations["location_id"].iloc[nearest].to_numpy()).all()
        assert sequence_id.startswith("lawnmower-s4:")


def _east_north(lon, lat):
    """(east, north) metres of the second point from the first, via UTM (independent of aeqd)."""
    x, y = Transformer.from_crs("EPSG:4326", UTM, always_xy=True).transform(lon, lat)
    return x[1] - x[0], y[1] - y[0]


def test_same_seed_same_flights_other_seed_other_flights(tmp_path):
    ortho = utm_ortho(tmp_path / "ortho.tif", size_m=300.0, pixel_m=0.5)
    runs = {}
    for name, seed in (("a", 7), ("b", 7), ("c", 8)):
        dataset = grid_dataset(tmp_path / name)
        fly(ortho, dataset, FlightConfig(**SMALL, pattern="random", frames=6, seed=seed))
        rows = flight_rows(dataset).drop(columns="geometry").reset_index(drop=True)
        runs[name] = (images_of(dataset / "flights"), rows)
    assert runs["a"][0] == runs["b"][0]
    assert runs["a"][1].equals(runs["b"][1])
    assert not np.allclose(runs["a"][1]["lon"], runs["c"][1]["lon"])


def test_bad_requests_are_refused_and_leave_nothing(site, tmp_path):
    ortho, dataset = site
    before = sorted(p.name for p in dataset.iterdir())
    with pytest.raises(InputError, match="no location of split 'val'"):
        fly(ortho, dataset, FlightConfig(**SMALL, split="val"))
    too_big = dataclasses.replace(FlightConfig(**SMALL, split="test"), leg_length_m=400.0,
                                  max_tries=5)
    with pytest.raises(InputError, match="no placement of flight 0 inside split 'test'"):
        fly(ortho, dataset, too_big)
    assert sorted(p.name for p in dataset.iterdir()) == before
    result = CliRunner().invoke(main, ["fly", str(ortho), "--out", str(dataset), "--legs", "0"])
    assert result.exit_code == 1 and "--legs" in result.output  # a bad value: one line


def test_cli_rerun_refuses_then_replaces(site):
    ortho, dataset = site
    args = ["fly", str(ortho), "--out", str(dataset), "--pattern", "random", "--frames", "3",
            "--size", "64x48", "--hfov", "60", "--altitude", "30", "--split", "test"]
    assert CliRunner().invoke(main, args).exit_code == 0
    again = CliRunner().invoke(main, args)
    assert again.exit_code == 1 and "pass --overwrite" in again.output
    assert again.output.strip().count("\n") == 0
    assert CliRunner().invoke(main, args + ["--overwrite"]).exit_code == 0
    assert len(flight_rows(dataset)) == 3


def test_an_index_without_flight_columns_still_reads(tmp_path):
    dataset = grid_dataset(tmp_path / "ds")
    path = dataset / "index.gpkg"
    old = gpd.GeoDataFrame({"tile_id": ["t"], "location_id": ["L0"], "platform": ["uav"],
                            "location": ["t.jpg"]}, geometry=gpd.points_from_xy([0], [0]),
                           crs="EPSG:4326")
    pyogrio.write_dataframe(old, path, layer="tiles", driver="GPKG",
                            layer_options={"OVERWRITE": "YES"})
    tiles = read_index(dataset).tiles
    assert tiles["sequence_id"].tolist() == [""] and tiles["frame"].isna().all()
    assert tiles["time_s"].isna().all()


def test_flight_frames_are_not_single_view_queries(site):
    """`g2cl evaluate` judges single views; a flight over the test split must not change it."""
    from g2cl.search.queries import query_views
    from geotiles.simulate import SimulateConfig, simulate

    ortho, dataset = site
    simulate(ortho, dataset, SimulateConfig(altitudes_m=(30.0,), width_px=64, height_px=48,
                                            hfov_deg=60.0, appearance=NEUTRAL))
    before, _ = query_views(read_index(dataset))
    fly(ortho, dataset, FlightConfig(**SMALL, split="test", seed=1))
    after, _ = query_views(read_index(dataset))
    assert len(flight_rows(dataset)) > 0
    assert sorted(after["query_id"]) == sorted(before["query_id"])


def test_a_lying_compass_changes_only_the_reported_heading(tmp_path):
    """Compass faults (an offset, a flip on every second leg) leave every frame's image, pose and
    true heading as without them; compass_deg is the truth plus the faults, by hand."""
    ortho = utm_ortho(tmp_path / "ortho.tif", size_m=300.0, pixel_m=0.5)
    config = dict(**{**SMALL, "legs": 3, "leg_length_m": 40.0}, seed=5)
    fly(ortho, grid_dataset(tmp_path / "true"), FlightConfig(**config))
    fly(ortho, grid_dataset(tmp_path / "lying"),
        FlightConfig(**config, compass_offset_deg=25.0, compass_flip_every=2))
    true, lying = flight_rows(tmp_path / "true"), flight_rows(tmp_path / "lying")
    assert images_of(tmp_path / "true" / "flights") == images_of(tmp_path / "lying" / "flights")
    assert "compass_deg" not in true.columns
    assert lying["heading_deg"].tolist() == true["heading_deg"].tolist()
    # Legs of 40 m and cross-overs of 20 m, a frame every 10 m: leg 2 (from 1) is frames 6-9,
    # the cross-overs 4-5 and 10-11 (a frame at a vertex belongs to the segment it starts).
    on_second_leg = np.isin(lying["frame"].to_numpy(), [6, 7, 8, 9])
    expected = (true["heading_deg"].to_numpy() + 25.0 + 180.0 * on_second_leg) % 360.0
    assert lying["compass_deg"].to_numpy() == pytest.approx(expected)
    from geotiles.index import reported_heading

    # The prior that tracking and evaluation are given: the compass where it lied, else the truth.
    assert reported_heading(flight_rows(tmp_path / "lying")) == pytest.approx(expected)
    assert reported_heading(flight_rows(tmp_path / "true")) == pytest.approx(true["heading_deg"].to_numpy())
    from g2cl.position.sequences import index_sequences

    (sequence,) = index_sequences(read_index(tmp_path / "lying"))
    assert sequence.heading_deg == pytest.approx(expected)  # what g2cl track turns frames by


@pytest.mark.parametrize("faults, problem", [
    (dict(compass_flip_every=2, compass_flip_probability=0.5), "two rules for the same flips"),
    (dict(pattern="random", compass_flip_every=2), "which only a lawnmower survey has"),
    (dict(compass_flip_every=5), "flips no leg of a survey of 2 leg"),
])
def test_compass_faults_that_contradict_each_other_are_refused(faults, problem):
    with pytest.raises(InputError, match=problem):
        FlightConfig(**SMALL, **faults)
