"""'No fix' as an answer (issue 36): what each fix rests on, the calibration file, and views
over a hole in the map answered "none" while the views around them register.

Truth here: stages and confidences worked by hand, and the simulator's true positions of a
flight flown with `geotiles fly --off-map` across a strip the map lacks (the orthophoto shows
that ground, the satellite raster has nodata there).
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pyogrio
import pytest
from click.testing import CliRunner
from rasterio.transform import from_origin

from g2cl.cli import main
from g2cl.position.track_stages import FILTER_CONFIDENT, frame_stages, hole_metrics, retrieval_confidence
from g2cl.search.calibration import Calibration, Platt, fix_stages, read_calibration, write_calibration
from geotiles.errors import InputError
from geotiles.geodesy import grid_spacing_m, haversine_m
from geotiles.index import read_index

pytestmark = pytest.mark.usefixtures("one_thread")


def test_fix_stages_by_hand():
    registered = np.array([True, True, False, False])
    confident = np.array([True, False, True, False])
    assert fix_stages(registered, confident).tolist() == ["registered", "registered", "retrieval",
                                                          "none"]
    stages = frame_stages(np.array(["registered", "retrieval", "retrieval", "retrieval"]),
                          np.array([True, False, False, False]), np.array([False, True, False, False]),
                          np.array([0.1, 0.1, FILTER_CONFIDENT, FILTER_CONFIDENT - 0.01]))
    assert stages.tolist() == ["registered", "retrieval", "filter", "none"]


def test_retrieval_confidence_is_the_softmax_of_the_best_locations_by_hand():
    similarities = np.array([[0.2, 0.9, 0.5, 0.1], [0.3, 0.3, 0.3, 0.3]])
    ids = np.array(["a", "b", "c", "d"])
    got = retrieval_confidence(ids, similarities, temperature=0.1, k=3)
    first = 1 / (1 + np.exp((0.5 - 0.9) / 0.1) + np.exp((0.2 - 0.9) / 0.1))
    assert got == pytest.approx([first, 1 / 3])


def test_hole_metrics_by_hand():
    off_map = np.array([False, True, True, False, False, False, True, True])
    fixed = np.array([True, True, False, True, True, True, False, False])
    errors = np.array([1.0, 30.0, 40.0, 25.0, 22.0, 3.0, 50.0, 60.0])
    found = hole_metrics(off_map, fixed, errors)
    # Frame 1 is a fix 30 m off over the hole; after the first hole the third frame is within
    # 20 m; the second hole ends the flight, so it has no recovery.
    assert found == {"off_map_frames": 4, "holes": 2, "off_map_fixes_beyond_20m": 1,
                     "recovery_frames": [3], "slowest_recovery_frames": 3}


def test_a_calibration_file_reads_back_and_refuses_what_is_not_one(tmp_path):
    fitted = Calibration({5.0: Platt(1.5, -0.5), 20.0: Platt(2.0, 1.0)}, "by hand", 12, "a" * 64)
    path = tmp_path / "calibration.json"
    write_calibration(fitted, path)
    assert read_calibration(path) == fitted
    confidence = np.array([0.05, 0.999])
    columns = fitted.columns(confidence)
    assert columns["calibrated_p20m"] == pytest.approx(1 / (1 + np.exp(-(2.0 * np.log(confidence / (
        1 - confidence)) + 1.0))))
    assert columns["confident"].tolist() == [False, True]
    fitted.check_model("a" * 64, path)
    with pytest.raises(InputError, match="fitted for checkpoint aaaaaaaaaaaa..., not for this"):
        fitted.check_model("b" * 64, path)
    values = json.loads(path.read_text())
    values["curves"]["within_5m"]["a"] = "1"
    path.write_text(json.dumps(values))
    with pytest.raises(InputError, match="curve within_5m must hold finite numbers"):
        read_calibration(path)


# --- a flight across a strip the map lacks ----------------------------------------------------


@pytest.fixture(scope="module")
def holed(tmp_path_factory):
    """240 m of textured ground at 0.3 m (tests/test_register's scene) mapped by a satellite
    raster without the strip 90-165 m east of its west edge (nodata), cut into 50 m tiles every
    25 m; one survey leg east across the strip at 50 m, flown over the full orthophoto."""
    from geotiles.cut import CutOptions, cut
    from geotiles.flight import FlightConfig, fly
    from tests.rasters import write_raster
    from tests.test_register import UTM, X0, Y0, scene

    root = tmp_path_factory.mktemp("holed")
    ground = scene(0)
    ortho = write_raster(root / "ortho.tif", ground, UTM, from_origin(X0, Y0, 0.3, 0.3))
    holed = ground.copy()
    holed[:, :, 300:550] = 0
    satellite = write_raster(root / "satellite.tif", holed, UTM, from_origin(X0, Y0, 0.3, 0.3),
                             nodata=0)
    data = root / "data"
    cut([satellite], data, CutOptions(scales=1, spacing_m=25.0, size_m=50.0, tile_px=160))
    fly(ortho, data, FlightConfig(legs=1, leg_length_m=160.0, leg_direction_deg=90.0,
                                  speed_m_s=10.0, frame_interval_s=1.0, altitude_m=50.0,
                                  altitude_noise_m=0.0, max_crab_deg=0.0, width_px=256,
                                  height_px=192, hfov_deg=72.0, off_map_m=80.0, seed=3))
    return data


def test_a_flight_crosses_the_hole_with_its_true_positions_kept(holed):
    index = read_index(holed)
    frames = index.uav().sort_values("frame")
    off_map = frames["off_map"].astype(bool).to_numpy()
    assert off_map.any() and not off_map[[0, -1]].any()
    locations = index.locations
    spacing = grid_spacing_m(locations["lon"].to_numpy(), locations["lat"].to_numpy())
    assert spacing == pytest.approx(25.0, rel=0.01)
    nearest = np.array([haversine_m(locations["lon"], locations["lat"], x, y).min()
                        for x, y in zip(frames["lon"], frames["lat"])])
    assert (nearest[off_map] > spacing).all() and (nearest[~off_map] <= spacing).all()


@pytest.mark.slow
def test_views_over_the_hole_are_answered_none_and_the_others_registered(holed, tmp_path,
                                                                         checkpoint):
    """An untrained model: retrieval is no evidence, so only registration (against every tile)
    can give a fix, and over the hole there is no tile to register against."""
    index = read_index(holed)
    frames = index.uav().sort_values("frame")
    images = [str(index.image_path(p)) for p in frames["location"]]
    tiles = len(index.satellite())
    out = tmp_path / "fixes.geojson"
    result = CliRunner().invoke(main, [
        "localise", *images, "--checkpoint", str(checkpoint), "--index", str(holed),
        "--register", "--register-k", str(tiles), "--out", str(out), "--device", "cpu", "-q"])
    assert result.exit_code == 0, result.output
    assert "no calibration:" in result.output  # the warning: retrieval alone is no fix here
    fixes = pyogrio.read_dataframe(out)
    # Truth: the frames whose footprint touches no tile's show only ground the map lacks.
    mapped = index.satellite().geometry.union_all()
    unseen = ~frames.geometry.intersects(mapped).to_numpy()
    assert unseen.sum() >= 3
    assert (fixes["stage"][unseen] == "none").all()
    assert fixes.geometry[unseen].isna().all()  # no position where there is no fix
    assert (fixes["stage"][~unseen] == "registered").mean() >= 0.8
    # Every fix given, over the hole's rim too, is right: none is a guess. (A frame tilted up to
    # 3 deg at 50 m has its nadir up to 2.6 m from the ground point its centre shows.)
    fixed = (fixes["stage"] != "none").to_numpy()
    assert set(fixes["stage"][fixed]) == {"registered"}
    assert haversine_m(fixes.geometry.x[fixed], fixes.geometry.y[fixed], frames["lon"][fixed],
                       frames["lat"][fixed]).max() < 3.0
    registered = fixes[fixed]
    gpx = tmp_path / "fixes.gpx"
    result = CliRunner().invoke(main, [
        "localise", *images, "--checkpoint", str(checkpoint), "--index", str(holed),
        "--register", "--register-k", str(tiles), "--out", str(gpx), "--device", "cpu", "-q"])
    assert result.exit_code == 0, result.output
    waypoints = pyogrio.read_dataframe(gpx, layer="waypoints")
    assert len(waypoints) == len(registered)  # a waypoint per fix, none for "none"


@pytest.mark.slow
def test_a_registered_track_across_the_hole_reports_no_wrong_fix_and_recovers(holed, tmp_path,
                                                                              checkpoint):
    index = read_index(holed)
    out = tmp_path / "track"
    result = CliRunner().invoke(main, [
        "track", "--checkpoint", str(checkpoint), "--index", str(holed), "--register",
        "--register-k", str(len(index.satellite())), "--out", str(out), "--device", "cpu", "-q"])
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / "metrics.json").read_text())
    frames = pd.read_csv(out / "track.csv")
    (sequence,) = frames["sequence_id"].unique()
    for estimate in ("filtered", "smoothed"):
        block = metrics["stages"][sequence][estimate]
        assert block["off_map_frames"] == int(frames["off_map"].sum()) > 0
        assert block["off_map_fixes_beyond_20m"] == 0
        assert block["slowest_recovery_frames"] is not None
        assert block["slowest_recovery_frames"] <= 3
    assert "no calibration given" in metrics["stages"]["rule"]


@pytest.fixture
def checkpoint(tmp_path):
    from tests.test_evaluate import random_checkpoint

    return random_checkpoint(tmp_path / "model.pt")


def test_the_calibration_is_monotone_and_never_extrapolated_below_its_views():
    """Brighton's case: every fitted view but one within 20 m, the miss among the most
    confident. An unconstrained curve falls with the confidence and calls the least confident
    views (those over unmapped ground) the surest; this one is flat, and a view less confident
    than any fitted is never confident."""
    from g2cl.search.calibration import fit_platt

    rng = np.random.default_rng(1)
    confidence = rng.uniform(0.16, 0.32, 60)
    errors = np.full(60, 3.0)
    errors[np.argmax(confidence)] = 31.0
    curve = fit_platt(confidence, errors < 20.0)
    assert curve.a == 0.0  # the slope the data would ask for is negative: held at 0
    assert curve(np.array([0.1]))[0] == pytest.approx(59 / 60, abs=1e-3)
    sure = Calibration.fit(np.linspace(0.3, 0.9, 400), np.full(400, 1.0), "all hits")
    assert sure.probability(np.array([0.12]), 20.0)[0] >= 0.99  # a flat, sure curve...
    assert sure.support == pytest.approx(0.3)
    assert sure.confident(np.array([0.12, 0.5])).tolist() == [False, True]  # ...not below 0.3


def test_no_fix_is_confident_at_or_below_a_fitted_miss_and_the_cross_validation_counts_by_hand():
    """The miss ceiling: a fitted view 20 m or more off at confidence 0.6 makes every fix at
    0.6 or less unconfident, however sure the curve; 19.99 m is no miss. The cross-validation
    of a calibration with no miss anywhere calls every held-out view above its fold's lowest
    confident, and counts none of them off."""
    from g2cl.search.calibration import cross_validate

    confidence = np.linspace(0.3, 0.9, 401)
    errors = np.full(401, 2.0)
    errors[200] = 25.0  # confidence 0.6
    errors[300] = 19.99  # 0.75: within 20 m
    fitted = Calibration.fit(confidence, errors, "one miss")
    assert fitted.miss_ceiling == pytest.approx(0.6)
    assert fitted.probability(np.array([0.55]), 20.0)[0] >= 0.99  # the curve alone says sure
    assert fitted.confident(np.array([0.55, 0.6, 0.6001, 0.8])).tolist() == [False, False, True, True]
    again = Calibration.from_dict(fitted.to_dict(), "round trip")
    assert again.miss_ceiling == fitted.miss_ceiling and again.support == fitted.support
    assert Calibration.fit(confidence, np.full(401, 2.0), "no miss").miss_ceiling == 0.0

    clean = cross_validate(confidence, np.full(401, 2.0), folds=5, repeats=3)
    assert clean["rule"]["confident_beyond_20m_share"] == 0.0
    # With no miss the curve is sure everywhere, so a held-out view is unconfident only below
    # its fold's lowest fitted confidence: counted by hand over the same folds.
    rng, by_hand = np.random.default_rng(0), 0
    for _ in range(3):
        fold = rng.permutation(401) % 5
        by_hand += sum(int((confidence[fold == f] >= confidence[fold != f].min()).sum()) for f in range(5))
    assert clean["rule"]["confident_share"] == pytest.approx(by_hand / (3 * 401))
    assert 1 - 3 / 401 <= clean["rule"]["confident_share"] < 1
    few = cross_validate(confidence[:4], np.full(4, 2.0))  # fewer views than folds: not run
    assert few["rule"] == few["curve_alone"] == {"confident_share": None,
                                                 "confident_beyond_20m_share": None}
    # With the one miss, the curve alone lets fixes beyond the ceiling through; the rule never
    # calls the miss itself confident unless its fold's ceiling is lower (it is the only miss,
    # so once held out, its fold has none): it is then counted, and counted the same by both.
    one = cross_validate(confidence, errors, folds=5, repeats=3)
    assert one["rule"]["confident_share"] < one["curve_alone"]["confident_share"]
    wrong_rule = one["rule"]["confident_beyond_20m_share"] * one["rule"]["confident_share"] * 401 * 3
    wrong_alone = (one["curve_alone"]["confident_beyond_20m_share"]
                   * one["curve_alone"]["confident_share"] * 401 * 3)
    assert wrong_rule == pytest.approx(wrong_alone) == pytest.approx(3)
