"""Registration of views against tiles, checked against the simulator's known truth.

The scene: a textured orthophoto made in code (UTM, fixed seed), cut by `geotiles cut` into
north-up tiles and rendered by `geotiles simulate` into UAV views with known camera positions
(jittered off the grid), headings, tilts and altitudes. Nothing about the registration is
known to the simulator: the truth it records is independent of the code under test.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner
from PIL import Image
from rasterio.transform import from_origin
from scipy import ndimage

from benchmarks.regions import SHARED_DATA
from g2cl.cli import main
from g2cl.evaluation.registered import registered_metrics, registered_table
from g2cl.position.register import RegisterConfig, register_view, reranked_order
from g2cl.position.views import (
    TileCache,
    footprint_corners,
    register_queries,
    uav_views,
)
from geotiles.cut import CutOptions, cut
from geotiles.errors import InputError
from geotiles.geodesy import haversine_m
from geotiles.index import read_index
from geotiles.simulate import SimulateConfig, simulate
from tests.rasters import write_raster
from tests.test_evaluate import (
    checkpoint,  # noqa: F401  (an untrained MobileNetV2 at 32 px)
)

UTM = "EPSG:32632"  # around 9 E, 45 N
X0, Y0 = 500_000.0, 4_985_000.0
BRIGHTON = SHARED_DATA / "brighton_uav"


def scene(seed: int, n: int = 800) -> np.ndarray:
    """(3, n, n) uint8 ground of random rectangles and discs over grain: the corners and blobs
    that buildings, cars and trees give SIFT on real imagery."""
    from PIL import ImageDraw

    rng = np.random.default_rng(seed)
    grain = ndimage.gaussian_filter(rng.normal(size=(n, n)), 1.5)
    base = (110 + 60 * grain / grain.std()).clip(40, 255).astype(np.uint8)
    image = Image.fromarray(np.stack([base] * 3, axis=-1))
    draw = ImageDraw.Draw(image)
    for _ in range(n * n // 700):
        x, y = rng.uniform(0, n, 2)
        w, h = rng.uniform(4, 30, 2)
        colour = tuple(int(c) for c in rng.integers(40, 256, 3))
        shape = draw.rectangle if rng.uniform() < 0.7 else draw.ellipse
        shape([x, y, x + w, y + h], fill=colour)
    return np.asarray(image).transpose(2, 0, 1).copy()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """240 m of textured ground at 0.3 m: 50 m tiles every 50 m, views from 50 m up (a 38 m
    north-up crop), jittered up to 6 m, tilted up to 3 deg, random headings."""
    root = tmp_path_factory.mktemp("register")
    ortho = write_raster(root / "ortho.tif", scene(0), UTM, from_origin(X0, Y0, 0.3, 0.3))
    data = root / "data"
    cut([ortho], data, CutOptions(scales=1, spacing_m=50.0, size_m=50.0, tile_px=160))
    simulate(ortho, data, SimulateConfig(altitudes_m=(50.0,), width_px=256, height_px=192,
                                         hfov_deg=72.0, jitter_m=6.0, max_tilt_deg=3.0, seed=1))
    return data


def own_tiles(gallery, views):
    """Each view's own location's tile first, then its other tiles: a perfect retrieval."""
    return np.array([np.argsort(gallery["location_id"].to_numpy() != location, kind="stable")
                     for location in views["location_id"]])


def test_simulated_views_register_to_the_simulators_truth(dataset):
    index = read_index(dataset)
    gallery = index.satellite().reset_index(drop=True)
    views = index.uav().reset_index(drop=True)
    assert len(views) >= 4
    table = uav_views(index, views["tile_id"])
    # The compass is 4 degrees off: the fit must see it and say by how much.
    table["heading_deg"] = table["heading_deg"] + 4.0
    found = register_queries(table, TileCache(index, gallery, RegisterConfig(k=1)),
                             own_tiles(gallery, views))
    assert found["registered"].all(), found["failure"].tolist()
    errors = haversine_m(found["lon"], found["lat"], views["lon"], views["lat"])
    jitter = haversine_m(gallery.set_index("location_id").loc[views["location_id"], "lon"],
                         gallery.set_index("location_id").loc[views["location_id"], "lat"],
                         views["lon"], views["lat"])
    assert jitter.max() > 2.0  # the views really are off their tiles' centres
    assert errors.max() < 0.3, errors
    assert np.abs(found["heading_correction_deg"] + 4.0).max() < 1.0
    assert found["altitude_m"].to_numpy() == pytest.approx(views["altitude_m"], rel=0.03)
    assert (found["inlier_share"] > 0.5).all()


def test_view_of_another_place_does_not_register(dataset):
    """Every view against the three tiles farthest from it (ground of the same kind, no
    overlap) and against unrelated ground: no fix at all."""
    index = read_index(dataset)
    gallery = index.satellite().reset_index(drop=True)
    views = index.uav().reset_index(drop=True)
    far = np.array([np.argsort(-haversine_m(gallery["lon"], gallery["lat"], lon, lat))[:3]
                    for lon, lat in zip(views["lon"], views["lat"])])
    assert min(haversine_m(gallery["lon"].to_numpy()[far[:, 2]],
                           gallery["lat"].to_numpy()[far[:, 2]], views["lon"], views["lat"])) > 60
    found = register_queries(uav_views(index, views["tile_id"]),
                             TileCache(index, gallery, RegisterConfig(k=3)), far)
    assert not found["registered"].any() and (found["tile_row"] == -1).all()
    assert found["lon"].isna().all()

    elsewhere = scene(7, n=400)[:, :160, :160].transpose(1, 2, 0).copy()  # unrelated ground
    view = np.asarray(Image.open(index.image_path(views["location"].iloc[0])).convert("RGB"))
    corners = footprint_corners(gallery.geometry.iloc[0], "t", None)
    result = register_view(view, (128, 96), [elsewhere, elsewhere[::-1].copy()],
                           [corners, corners], expected_scales=[0.9, 0.9])
    assert not result.registered and result.tile == -1 and np.isnan(result.lon)
    assert result.failure and result.verified_inliers == (0, 0)


def test_featureless_tile_falls_back_to_the_retrieval_estimate(dataset):
    index = read_index(dataset)
    gallery = index.satellite().reset_index(drop=True)
    view_row = index.uav().reset_index(drop=True).iloc[[0]]
    blank = np.full((160, 160, 3), 128, np.uint8)
    view = np.asarray(Image.open(index.image_path(view_row["location"].iloc[0])).convert("RGB"))
    corners = footprint_corners(gallery.geometry.iloc[0], "t", None)
    result = register_view(view, (128, 96), [blank], [corners])
    assert not result.registered and "0 matches" in result.failure
    registrations = pd.DataFrame([{
        **{name: getattr(result, name) for name in (
            "registered", "lon", "lat", "heading_correction_deg", "scale", "altitude_m",
            "inliers", "matches", "inlier_share", "failure")},
        "tile_row": -1, "reranked_rows": np.array([3]),
        "ms_view": 0.0, "ms_view_features": 0.0, "ms_tile_features": 0.0, "ms_match": 0.0}])
    queries = view_row.rename(columns={"tile_id": "query_id"})
    table = registered_table(queries, gallery, np.array([[3, 1, 2, 0, 4]]), registrations, 5)
    assert table["source"].iloc[0] == "retrieval top-1" and not table["registered"].iloc[0]
    assert (table["lon"].iloc[0], table["lat"].iloc[0]) == (gallery["lon"].iloc[3],
                                                            gallery["lat"].iloc[3])


def test_reranking_orders_by_verified_inliers_then_by_distance_to_the_agreed_position():
    inf = np.inf
    # no agreement information: inliers, retrieval order breaking ties
    assert reranked_order([0, 30, 0, 30, 12], [inf] * 5).tolist() == [1, 3, 4, 0, 2]
    # tiles 0, 2 and 3 place the view where the winner does: tied at the winner's 45 inliers,
    # nearest centre first, before tile 4 (30 inliers, elsewhere) and tile 1 (none)
    assert reranked_order([45, 0, 45, 45, 30], [9.0, inf, 3.0, 6.0, inf]).tolist() == [2, 3, 0,
                                                                                        4, 1]
    assert reranked_order([0, 0, 0], [inf] * 3).tolist() == [0, 1, 2]


def test_tile_cache_keeps_only_the_most_recently_used_tiles(dataset):
    index = read_index(dataset)
    cache = TileCache(index, index.satellite().reset_index(drop=True), RegisterConfig(), size=2)
    first, second = cache.get(0), cache.get(1)
    assert cache.get(0) is first  # kept, and now the most recent
    cache.get(2)  # evicts tile 1, the least recently used
    assert cache.get(0) is first
    again = cache.get(1)
    assert again is not second and np.array_equal(again[1].points, second[1].points)


def test_registered_metrics_are_recomputed_from_the_table():
    table = pd.DataFrame({
        "location_id": ["a", "b", "c", "d"],
        "registered": [True, True, False, True],
        "error_m": [0.4, 1.5, 30.0, 0.9],
        "top1_error_m": [4.0, 30.0, 30.0, 3.0],
        **{f"reranked_location_{n}": col for n, col in enumerate(
            [["a", "x", "c", "x"], ["x", "b", "x", "x"], ["x", "x", "x", "x"],
             ["x", "x", "x", "x"], ["x", "x", "x", "d"]], start=1)},
        **{name: [1.0, 2.0, 3.0, 4.0] for name in ("ms_view", "ms_view_features",
                                                  "ms_tile_features", "ms_match")},
    })
    block = registered_metrics(table, k=5, matcher="sift")
    assert block["registration_rate"] == 0.75
    assert block["reranked_recall@1"] == 0.5 and block["reranked_recall@5"] == 1.0
    assert block["localisation"]["median_m"] == pytest.approx(1.2)
    assert block["localisation"]["within_1m"] == 0.5 and block["localisation"]["within_2m"] == 0.75
    assert block["localisation_registered_only"]["within_1m"] == pytest.approx(2 / 3)


def test_bad_inputs_are_named(dataset, tmp_path):
    index = read_index(dataset)
    tile = np.zeros((64, 64, 3), np.uint8)
    corners = footprint_corners(index.satellite().geometry.iloc[0], "t", None)
    # A view too small to register is not registered, as one without a plausible fit is not:
    # the retrieval estimate stands for it, and the flight it belongs to goes on.
    small = register_view(np.zeros((20, 40, 3), np.uint8), (10, 10), [tile], [corners])
    assert not small.registered and small.tile == -1 and np.isnan(small.lon)
    assert small.failure == "view of 40x20 px is too small to register (at least 32 px a side)"
    tiny = tmp_path / "tiny.jpg"
    Image.fromarray(np.full((30, 40, 3), 128, np.uint8)).save(tiny)
    views = pd.DataFrame([{"image": tiny, "heading_deg": 10.0, "altitude_m": np.nan,
                           "gsd_m": np.nan, "tilt_deg": 0.0, "tilt_azimuth_deg": 0.0}])
    found = register_queries(views, TileCache(index, index.satellite().reset_index(drop=True),
                                              RegisterConfig(k=1)), np.array([[0]]))
    assert not found["registered"].iloc[0] and found["tile_row"].iloc[0] == -1
    assert found["failure"].iloc[0].startswith("view of 22x22 px is too small to register")
    with pytest.raises(InputError, match="matcher must be one of sift, dense, aliked, "
                                         "aliked-n16rot, disk, not 'lightglue'"):
        RegisterConfig(matcher="lightglue")
    gallery = index.satellite().reset_index(drop=True)
    no_footprint = gallery.copy()
    no_footprint.loc[0, "geometry"] = None
    with pytest.raises(InputError, match="has no footprint"):
        TileCache(index, no_footprint, RegisterConfig()).get(0)
    moved = gallery.copy()
    moved.loc[0, "location"] = "satellite/nowhere.jpg"
    with pytest.raises(InputError, match="nowhere.jpg: image of gallery tile .* is missing"):
        TileCache(index, moved, RegisterConfig()).get(0)


def test_cli_refuses_an_unknown_matcher_in_one_line(tmp_path):
    result = CliRunner().invoke(main, ["evaluate", "--checkpoint", str(tmp_path / "x.pt"),
                                       "--index", str(tmp_path), "--out", str(tmp_path / "e"),
                                       "--register", "--matcher", "lightglue"])
    assert result.exit_code == 1
    assert result.output.strip().count("\n") == 0 and "'lightglue' is not one of 'sift', 'dense'" in result.output
    assert not (tmp_path / "e").exists()


@pytest.mark.shared_data
@pytest.mark.skipif(not BRIGHTON.is_dir(), reason=f"real drone photos absent ({BRIGHTON})")
def test_brighton_photo_registers_near_its_gps_position(tmp_path):
    """A real DJI photo against tiles of the site's point-cloud orthophoto: its registered
    position lies within 3 m of its EXIF GPS position (the GPS of a consumer drone is itself
    good to a metre or two), although the nearest tile centre is several metres away."""
    from geotiles.photos import read_pose

    photo = BRIGHTON / "DJI_0030.JPG"
    data = tmp_path / "brighton"
    cut([BRIGHTON / "brighton_pointcloud_rgb_0p1m.tif"], data,
        CutOptions(scales=1, spacing_m=10.0, size_m=28.0, tile_px=128, max_invalid=0.3))
    index = read_index(data)
    gallery = index.satellite().reset_index(drop=True)
    pose = read_pose(photo)
    distances = haversine_m(gallery["lon"], gallery["lat"], pose.lon, pose.lat)
    nearest = np.argsort(distances)[:3]
    assert distances[nearest[0]] > 2.0
    width, _ = pose.ground_size_m()
    views = pd.DataFrame([{"image": photo, "heading_deg": pose.heading_deg,
                           "altitude_m": pose.height_above_ground_m,
                           "gsd_m": width / pose.width_px, "tilt_deg": 0.0,
                           "tilt_azimuth_deg": 0.0}])
    found = register_queries(views, TileCache(index, gallery, RegisterConfig(k=3)),
                             nearest[None, :])
    assert found["registered"].iloc[0], found["failure"].iloc[0]
    error = haversine_m(found["lon"].iloc[0], found["lat"].iloc[0], pose.lon, pose.lat)
    assert error < 3.0


@pytest.mark.slow
def test_cli_evaluate_register_adds_its_block_and_leaves_retrieval_alone(
        dataset, tmp_path, checkpoint, one_thread):  # noqa: F811 (the fixture)
    import pyogrio

    base = ["evaluate", "--checkpoint", str(checkpoint), "--index", str(dataset),
            "--device", "cpu", "-q"]
    plain, registered = tmp_path / "plain", tmp_path / "registered"
    assert CliRunner().invoke(main, base + ["--out", str(plain)]).exit_code == 0
    result = CliRunner().invoke(main, base + ["--out", str(registered), "--register",
                                              "--register-k", "16"])
    assert result.exit_code == 0, result.output
    before = json.loads((plain / "metrics.json").read_text())
    after = json.loads((registered / "metrics.json").read_text())
    block = after.pop("registered")
    for key in ("recall@1", "recall@5", "ap", "sdm@1", "localisation", "by_scale"):
        assert after[key] == before[key]
    table = pd.read_csv(registered / "registered.csv", keep_default_na=False,
                        na_values={c: [""] for c in ("scale", "altitude_estimate_m",
                                                     "heading_correction_deg", "inlier_share")})
    assert registered_metrics(table, k=16, matcher="sift") == block
    # every tile of the scene is among the 16 registered, so geometry finds the right one
    assert block["registration_rate"] == 1.0 and block["reranked_recall@1"] == 1.0
    assert block["localisation"]["p90_m"] < 0.3
    index = read_index(dataset)
    truth = index.uav().set_index("tile_id").loc[table["query_id"]]
    assert haversine_m(table["lon"], table["lat"], truth["lon"], truth["lat"]).max() < 0.3
    layers = {name for name, _ in pyogrio.list_layers(registered / "results.gpkg")}
    assert "registered" in layers


def diagonal_crossing(corners_lonlat: np.ndarray) -> np.ndarray:
    """lon/lat where the diagonals of a quadrilateral cross, computed in local metres."""
    from pyproj import Transformer

    # An azimuthal equidistant frame of its own, not the project's (a transverse Mercator).
    lon0, lat0 = corners_lonlat.mean(axis=0)
    local = Transformer.from_crs("EPSG:4326", f"+proj=aeqd +lat_0={lat0} +lon_0={lon0} +datum=WGS84 +units=m",
                                 always_xy=True)
    (a, b, c, d) = np.column_stack(local.transform(corners_lonlat[:, 0], corners_lonlat[:, 1]))
    # a + t (c - a) = b + u (d - b)
    t, _ = np.linalg.solve(np.column_stack([c - a, b - d]), b - a)
    return np.array(local.transform(*(a + t * (c - a)), direction="INVERSE"))


@pytest.mark.slow
def test_cli_localise_register_places_images_without_heading_or_altitude(
        dataset, tmp_path, checkpoint, one_thread):  # noqa: F811 (the fixture)
    """Plain JPEGs with no EXIF: no compass, no altitude prior; SIFT's rotation and scale
    invariance must still place them."""
    import shutil

    index = read_index(dataset)
    views = index.uav().iloc[:3]
    out = tmp_path / "where.csv"
    # Copies outside the index: the index's own views would take their heading from it.
    (tmp_path / "plain").mkdir()
    plain = [shutil.copy(index.image_path(p), tmp_path / "plain" / f"{i}.jpg")
             for i, p in enumerate(views["location"])]
    result = CliRunner().invoke(main, [
        "localise", *map(str, plain),
        "--checkpoint", str(checkpoint), "--index", str(dataset), "--out", str(out),
        "--device", "cpu", "--register", "--register-k", "16", "--unrotated"])
    assert result.exit_code == 0, result.output
    table = pd.read_csv(out)
    assert table["registered"].all() and (table["stage"] == "registered").all()
    # Without the camera's attitude the fix is the ground point of the image centre, which the
    # simulator's footprint gives: where its diagonals cross (a homography keeps lines).
    centres = np.array([diagonal_crossing(np.asarray(g.exterior.coords)[:4])
                        for g in views.geometry])
    errors = haversine_m(table["fix_lon"], table["fix_lat"], centres[:, 0], centres[:, 1])
    assert errors.max() < 0.3
    # the heading of each image is what the fit recovers: none was given
    recovered = np.asarray(table["registered_heading_correction_deg"]) % 360
    assert np.abs((recovered - views["heading_deg"].to_numpy() + 180) % 360 - 180).max() < 1.0


def test_cli_evaluate_register_names_a_missing_tile_and_writes_nothing(
        dataset, tmp_path, checkpoint, one_thread):  # noqa: F811 (the fixture)
    import shutil

    copy = tmp_path / "data"
    shutil.copytree(dataset, copy)
    tile = read_index(copy).satellite()["location"].iloc[0]
    (copy / tile).unlink()
    out = tmp_path / "eval"
    result = CliRunner().invoke(main, [
        "evaluate", "--checkpoint", str(checkpoint), "--index", str(copy), "--out",
        str(out), "--device", "cpu", "-q", "--register", "--register-k", "16"])
    assert result.exit_code == 1
    assert result.output.strip().count("\n") == 0 and Path(tile).name in result.output
    assert not out.exists() or not any(out.iterdir())


def test_region_report_shows_retrieval_and_registered_estimates_side_by_side(tmp_path):
    from g2cl.pipeline.report import add_registration_report

    summary = {"mean_m": 2.0, "median_m": 1.5, "p90_m": 3.0,
               **{f"within_{m}m": m / 100 for m in (1, 2, 5, 10, 20, 50)}}
    retrieval = {**summary, "median_m": 3.9}
    metrics = {"recall@1": 0.8, "recall@5": 0.95, "registered": {
        "registration_rate": 0.9, "localisation": summary,
        "retrieval_top1_localisation": retrieval,
        "reranked_recall@1": 0.92, "reranked_recall@5": 0.95}}
    photos = pd.DataFrame({"image": ["a/DJI_1.JPG"], "error_m": [9.7], "fix_error_m": [1.3],
                           "stage": ["registered"]})
    report = tmp_path / "report.md"
    report.write_text("# Region run\n")
    add_registration_report(report, metrics, photos)
    text = report.read_text()
    assert text.startswith("# Region run\n\n## Registration")
    assert "| median | 3.90 m | 1.50 m |" in text
    assert "| Recall@1 | 80.0% | 92.0% (re-ranked) |" in text
    assert "| DJI_1.JPG | 9.7 | 1.3 | registered |" in text


def test_cli_evaluate_register_refuses_tiles_without_footprints(dataset, tmp_path, checkpoint,  # noqa: F811
                                                                 one_thread):
    import shutil

    from geotiles.index import update_index

    copy = tmp_path / "data"
    shutil.copytree(dataset, copy)
    tiles = read_index(copy).tiles
    tiles.loc[tiles["platform"] == "satellite", "geometry"] = None
    update_index(copy, tiles=tiles)
    out = tmp_path / "eval"
    result = CliRunner().invoke(main, [
        "evaluate", "--checkpoint", str(checkpoint), "--index", str(copy), "--out", str(out),
        "--device", "cpu", "-q", "--register"])
    assert result.exit_code == 1
    assert result.output.strip().count("\n") == 0
    assert "index.gpkg: tile" in result.output and "has no footprint polygon" in result.output
    assert not (out / "metrics.json").exists() and not (out / "registered.csv").exists()
