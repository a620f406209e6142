"""Evaluation on hand-made features whose metrics are worked out by hand, and end to end by CLI."""

import json
import math
import shutil
from pathlib import Path

import geopandas as gpd
import numpy as np
import pandas as pd
import pyogrio
import pytest
import torch
from click.testing import CliRunner
from PIL import Image
from pyproj import Geod
from shapely.geometry import box

from g2cl.cli import main
from g2cl.evaluation.evaluate import evaluate_features
from g2cl.evaluation.files import read_tables, recompute_metrics, write_evaluation
from g2cl.search.metrics import metrics_from_rankings
from g2cl.search.queries import gallery_tiles, query_views
from geotiles.errors import InputError
from geotiles.index import make_locations, make_tiles, read_index, write_index

RADIUS_M = 6_371_008.8
TAU = 0.1
# 2**-13 degrees: exact in float32 near lon 120 / lat 30, so SDM's float32 cast changes nothing.
STEP = 2.0**-13
LOCATIONS = {"A": (120.0, 30.0), "B": (120.0 + STEP, 30.0), "C": (120.0 + 2 * STEP, 30.0),
             "D": (120.0, 30.0 + STEP)}
GALLERY = ["A80", "A100", "B80", "B100", "C80", "C100", "D80", "D100"]
# Each query's score for each gallery tile (gallery features are one-hot, so the cosine is the
# entry over the query's norm): 8 for its best tile down to 1, i.e. these rankings
#   qA: A80 B80 A100 C80 D80 B100 C100 D100
#   qB: A80 C80 D80 A100 C100 B80 D100 B100
#   qC: D80 C80 C100 A80 A100 B80 B100 D100
SCORES = {
    "qA": {"A80": 8, "B80": 7, "A100": 6, "C80": 5, "D80": 4, "B100": 3, "C100": 2, "D100": 1},
    "qB": {"A80": 8, "C80": 7, "D80": 6, "A100": 5, "C100": 4, "B80": 3, "D100": 2, "B100": 1},
    "qC": {"D80": 8, "C80": 7, "C100": 6, "A80": 5, "A100": 4, "B80": 3, "B100": 2, "D100": 1},
}
QUERIES = {"qA": ("A", 80.0), "qB": ("B", 100.0), "qC": ("C", 80.4)}


def closeness(steps: float) -> float:
    """DenseUAV's exp(-s d) for a distance of ``steps`` x STEP degrees, s = 5000."""
    return math.exp(-5000 * steps * STEP)


def sphere_m(a, b) -> float:
    """Great-circle metres between two (lon, lat) points on the project's sphere, by pyproj."""
    return Geod(a=RADIUS_M, b=RADIUS_M).inv(a[0], a[1], b[0], b[1])[2]


def hand_tables():
    locations = pd.DataFrame({"location_id": list(LOCATIONS),
                              "lon": [p[0] for p in LOCATIONS.values()],
                              "lat": [p[1] for p in LOCATIONS.values()]})
    gallery = gpd.GeoDataFrame({
        "tile_id": GALLERY,
        "location_id": [t[0] for t in GALLERY],
        "lon": [LOCATIONS[t[0]][0] for t in GALLERY],
        "lat": [LOCATIONS[t[0]][1] for t in GALLERY],
        "scale": pd.array([int(t[1:]) for t in GALLERY], dtype="Int64"),
        "epoch": "2020",
        "location": [f"satellite/{t}.jpg" for t in GALLERY],
    }, geometry=[box(*np.array(LOCATIONS[t[0]]) - 1e-5, *np.array(LOCATIONS[t[0]]) + 1e-5)
                 for t in GALLERY], crs="EPSG:4326")
    queries = pd.DataFrame({
        "query_id": list(QUERIES),
        "location_id": [v[0] for v in QUERIES.values()],
        "lon": [LOCATIONS[v[0]][0] for v in QUERIES.values()],
        "lat": [LOCATIONS[v[0]][1] for v in QUERIES.values()],
        "altitude_m": [v[1] for v in QUERIES.values()],
        "image": [f"uav/{q}.jpg" for q in QUERIES],
    })
    query_features = np.array([[SCORES[q][t] for t in GALLERY] for q in QUERIES], np.float32)
    return queries, query_features, gallery, np.eye(len(GALLERY), dtype=np.float32), locations


@pytest.fixture
def evaluation():
    queries, query_features, gallery, gallery_features, locations = hand_tables()
    return evaluate_features(queries, query_features, gallery, gallery_features, locations,
                             temperature=TAU, refine_k=2)


def test_metrics_of_hand_made_rankings(evaluation):
    metrics = evaluation.metrics
    assert metrics["queries"] == 3 and metrics["gallery_images"] == 8
    assert metrics["ranking_depth"] == 8  # the gallery is smaller than 100
    # First hits at positions 0 (qA), 5 (qB) and 1 (qC).
    assert metrics["recall@1"] == pytest.approx(1 / 3)
    assert metrics["recall@5"] == pytest.approx(2 / 3)
    assert "recall@10" not in metrics  # deeper than the ranking
    # AP (University-1652 trapezoids) with positives at 0-based positions
    #   qA {0, 2}: ((1 + 1)/2 + (1/2 + 2/3)/2) / 2 = 19/24
    #   qB {5, 7}: ((0 + 1/6)/2 + (1/7 + 2/8)/2) / 2 = 47/336
    #   qC {1, 2}: ((0 + 1/2)/2 + (1/2 + 2/3)/2) / 2 = 5/12
    assert metrics["ap"] == pytest.approx((19 / 24 + 47 / 336 + 5 / 12) / 3)
    assert metrics["ap_source"] == "search"
    # SDM@K: locations of the top K at distances (in STEPs) from the query's location:
    #   qA: A B A C D ... -> 0, 1, 0, 2, 1;  qB (at B): A C D A C -> 1, 1, sqrt 2, 1, 1
    #   qC (at C): D C C A A -> sqrt 5, 0, 0, 2, 2
    distances = {"qA": [0, 1, 0, 2, 1], "qB": [1, 1, math.sqrt(2), 1, 1],
                 "qC": [math.sqrt(5), 0, 0, 2, 2]}
    for k in (1, 3, 5):
        weights = [1 - i / k for i in range(k)]
        expected = np.mean([sum(w * closeness(d) for w, d in zip(weights, distances[q][:k]))
                            / sum(weights) for q in QUERIES])
        assert metrics[f"sdm@{k}"] == pytest.approx(expected, rel=1e-6), k
    # Top-1 centres: A for qA (0 m), A for qB (one STEP west of B), D for qC (at C).
    top1 = metrics["localisation"]["top1"]
    qb_error = sphere_m(LOCATIONS["A"], LOCATIONS["B"])
    qc_error = sphere_m(LOCATIONS["D"], LOCATIONS["C"])
    assert top1["mean_m"] == pytest.approx((0 + qb_error + qc_error) / 3, rel=1e-6)
    assert top1["median_m"] == pytest.approx(qb_error, rel=1e-9)


def test_breakdowns_by_altitude_and_scale(evaluation):
    by_altitude = evaluation.metrics["by_altitude"]
    assert sorted(by_altitude) == ["100", "80"]  # 80.4 m rounds to 80
    assert by_altitude["80"]["queries"] == 2 and by_altitude["80"]["recall@1"] == 0.5
    assert by_altitude["100"]["recall@1"] == 0.0
    by_scale = evaluation.metrics["by_scale"]
    assert sorted(by_scale) == ["100", "80"]
    # Scale 80 alone ranks qA: A B C D (hit), qB: A C D B (B at 3), qC: D C A B (C at 1).
    assert by_scale["80"]["gallery_images"] == 4
    assert by_scale["80"]["recall@1"] == pytest.approx(1 / 3)
    # AP with one positive each: 1, (0/3 + 1/4)/2 = 1/8, (0/1 + 1/2)/2 = 1/4.
    assert by_scale["80"]["ap"] == pytest.approx((1 + 1 / 8 + 1 / 4) / 3)
    # Scale 100: qA: A B C D (hit), qB: A C D B (miss), qC: C A B D (hit).
    assert by_scale["100"]["recall@1"] == pytest.approx(2 / 3)


def test_predictions_hold_estimate_rank_and_confidence(evaluation):
    predictions = evaluation.predictions.set_index("query_id")
    assert predictions["true_rank"].tolist() == [1, 6, 2]
    assert predictions.loc["qB", "top1_location_id"] == "A"
    # refine_k = 2: qA's estimate is the softmax-weighted mean (temperature TAU) of A and B, on
    # one parallel: cosines 8 and 7 over a norm of sqrt(204) give B the weight exp(-gap / TAU).
    weight_b = math.exp(-(1 / math.sqrt(204)) / TAU)
    lon = 120.0 + STEP * weight_b / (1 + weight_b)
    assert predictions.loc["qA", "lon"] == pytest.approx(lon, abs=1e-10)
    assert predictions.loc["qA", "lat"] == pytest.approx(30.0, abs=1e-10)
    assert predictions.loc["qA", "error_m"] == pytest.approx(
        sphere_m((lon, 30.0), LOCATIONS["A"]), rel=1e-6)
    # Confidence of qA: distinct locations' best scores 8, 7, 5, 4 over a norm of sqrt(204).
    gaps = np.array([0, 1, 3, 4]) / math.sqrt(204)
    assert predictions.loc["qA", "confidence"] == pytest.approx(1 / np.exp(-gaps / TAU).sum())


def test_rankings_reproduce_metrics_json(evaluation, tmp_path):
    written = write_evaluation(evaluation, tmp_path, {"query_split": "test"})
    on_disk = json.loads((tmp_path / "metrics.json").read_text())
    assert on_disk == json.loads(json.dumps(written))
    # Through the project's recomputation ...
    recomputed = recompute_metrics(tmp_path, refine_k=2)
    assert {key: on_disk[key] for key in recomputed} == json.loads(json.dumps(recomputed))
    # ... and straight from the CSVs with g2cl.search.metrics, for the whole set and one scale.
    tables = read_tables(tmp_path)
    queries = tables["queries"][["query_id", "location_id", "lon", "lat", "ap"]]
    direct = metrics_from_rankings(tables["rankings"], queries, tables["gallery"],
                                   tables["locations"], refine_k=2, refine_temperature=TAU)
    for key in ("recall@1", "recall@5", "ap", "sdm@1", "sdm@3", "sdm@5", "localisation"):
        assert direct[key] == on_disk[key], key
    scale_rankings = pd.read_csv(tmp_path / "rankings_scale_100.csv",
                                 dtype={"query_id": str, "tile_id": str, "location_id": str})
    scale_queries = tables["queries"][["query_id", "location_id", "lon", "lat"]].assign(
        ap=tables["queries"]["ap_scale_100"])
    gallery = tables["gallery"]
    scale = metrics_from_rankings(scale_rankings, scale_queries, gallery[gallery["scale"] == 100],
                                  tables["locations"], refine_k=2)
    assert scale["recall@1"] == on_disk["by_scale"]["100"]["recall@1"]
    assert scale["ap"] == on_disk["by_scale"]["100"]["ap"]
    rankings = pd.read_csv(tmp_path / "rankings.csv", dtype=str)
    assert list(rankings.columns) == ["query_id", "rank", "tile_id", "location_id", "score"]
    assert rankings[rankings.query_id == "qB"]["tile_id"].tolist() == [
        "A80", "C80", "D80", "A100", "C100", "B80", "D100", "B100"]
    for name in ("results.gpkg", "errors_map.png", "error_cdf.png", "recall_at_k.png"):
        assert (tmp_path / name).stat().st_size > 0, name


def test_no_gallery_image_of_the_query_location_is_a_miss(tmp_path):
    queries, query_features, gallery, gallery_features, locations = hand_tables()
    keep = (gallery["location_id"] != "B").to_numpy()
    result = evaluate_features(queries, query_features, gallery[keep], gallery_features[keep],
                               locations, temperature=TAU)
    assert pd.isna(result.predictions.set_index("query_id").loc["qB", "true_rank"])
    # qB has AP 0 and counts in the mean: qA {0, 1} -> 1, qC {1, 2} -> 5/12.
    assert result.metrics["ap"] == pytest.approx((1 + 0 + 5 / 12) / 3)
    write_evaluation(result, tmp_path, {})  # an empty rank is written and read back
    assert recompute_metrics(tmp_path)["ap"] == pytest.approx(result.metrics["ap"])


# --- index-level choices and the command line -------------------------------------------------


def write_dataset(directory, splits=("test", "test", "train")):
    """Three locations 20 m apart, two satellite scales each and one UAV view (two for L0).

    Each location's images share a colour pattern of their own, so even a random encoder
    tends to match them.
    """
    directory.mkdir(exist_ok=True)
    rng = np.random.default_rng(0)
    ids = ["L0", "L1", "L2"]
    lon = 7.0 + np.arange(3) * 20 / 77_000
    lat = np.full(3, 45.0)
    rows, footprints = [], []
    for location, x in zip(ids, lon):
        pattern = rng.integers(0, 256, (8, 8, 3))
        views = [("sat", 50, None), ("sat", 100, None), ("uav", None, 80.0)]
        if location == "L0":
            views.append(("uav", None, 100.0))
        for kind, scale, altitude in views:
            name = f"{kind}_{location}_{scale or int(altitude)}.jpg"
            noisy = np.clip(pattern + rng.normal(0, 20, pattern.shape), 0, 255).astype(np.uint8)
            Image.fromarray(noisy).resize((32, 32), Image.NEAREST).save(directory / name)
            rows.append({"tile_id": name[:-4], "location_id": location,
                         "platform": "satellite" if kind == "sat" else "uav", "scale": scale,
                         "epoch": "2020", "altitude_m": altitude, "lon": x, "lat": 45.0,
                         "location": name})
            footprints.append(box(x - 1e-4, 45.0 - 1e-4, x + 1e-4, 45.0 + 1e-4))
    write_index(directory, make_locations(ids, lon, lat, list(splits)),
                make_tiles(rows, footprints), {"made_by": "test"})
    return directory


def test_query_split_and_gallery_with_distractors(tmp_path):
    index = read_index(write_dataset(tmp_path))
    queries, split = query_views(index)
    assert split == "test" and sorted(queries["query_id"]) == ["uav_L0_100", "uav_L0_80",
                                                               "uav_L1_80"]
    gallery = gallery_tiles(index)
    assert len(gallery) == 6 and "L2" in set(gallery["location_id"])  # L2 only a distractor
    assert set(gallery_tiles(index, splits=["train"])["location_id"]) == {"L2"}
    with pytest.raises(InputError, match="no satellite tiles of split"):
        gallery_tiles(index, splits=["buffer"])
    with pytest.raises(InputError, match="no UAV views of split 'val'"):
        query_views(index, "val")


def test_validation_and_evaluation_search_the_same_selection(tmp_path):
    """A run trained on scale 50 and 80 m views is validated (best.pt, on 'val') and evaluated
    on those."""
    from g2cl.model.card import Selection
    from g2cl.train.config import TrainConfig
    from g2cl.train.pairs import pair_tables

    data = write_dataset(tmp_path, splits=("val", "val", "train"))
    index = read_index(data)
    config = TrainConfig(index=str(data), scales=(50,), altitudes=(80.0,))
    selection = Selection.of(config)
    queries, _ = query_views(index, "val", selection=selection)
    gallery = gallery_tiles(index, selection)
    # By hand: one 80 m view at each val location, the scale-50 tile of every location.
    assert sorted(queries["query_id"]) == ["uav_L0_80", "uav_L1_80"]
    assert sorted(gallery["tile_id"]) == ["sat_L0_50", "sat_L1_50", "sat_L2_50"]
    tables = pair_tables(index, config)
    names = [Path(tables.images[i]).stem for i in tables.query_images]
    assert sorted(names) == sorted(queries["query_id"])
    assert sorted(Path(tables.images[i]).stem for i in tables.gallery_images) == sorted(gallery["tile_id"])
    assert Selection.of(config, setting=None) == selection and Selection.of(config, scales=(100,)).scales == (100,)


def test_without_split_every_uav_view_is_a_query(tmp_path):
    index = read_index(write_dataset(tmp_path, splits=("", "", "")))
    queries, split = query_views(index)
    assert split is None and len(queries) == 4


def random_checkpoint(path):
    """A checkpoint of an untrained MobileNetV2 at 32 px (seeded: the same file every time)."""
    from g2cl.model.encoder import build_encoder
    from g2cl.train.checkpoints import capture_rng_state, save_checkpoint
    from g2cl.train.config import TrainConfig

    torch.manual_seed(0)
    encoder = build_encoder("mobilenet_v2", "random")
    optimizer = torch.optim.AdamW(encoder.parameters())
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 1.0)
    config = TrainConfig(backbone="mobilenet_v2", weights="random", image_size=32)
    return save_checkpoint(path, model=encoder, optimizer=optimizer, scheduler=scheduler,
                           epoch=1, config=config, rng_state=capture_rng_state(), metrics={})


@pytest.fixture
def checkpoint(tmp_path):
    return random_checkpoint(tmp_path / "model.pt")


@pytest.mark.slow
def test_cli_evaluate_end_to_end(tmp_path, checkpoint):
    from g2cl.model.checkpoint import load_model
    from g2cl.model.embed import embed_images

    torch.set_num_threads(1)
    dataset = write_dataset(tmp_path / "data")
    out = tmp_path / "eval"
    args = ["evaluate", "--checkpoint", str(checkpoint), "--index", str(dataset),
            "--out", str(out), "--device", "cpu", "-q"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["queries"] == 3 and metrics["gallery_images"] == 6
    assert metrics["gallery"]["distractor_locations"] == 1 and metrics["query_split"] == "test"

    # Independent truth: the dense query x gallery cosine matrix of the same embeddings.
    encoder, _ = load_model(checkpoint)
    index = read_index(dataset)
    queries, _ = query_views(index)
    gallery = gallery_tiles(index)
    q = embed_images(encoder, [dataset / p for p in queries["image"]], image_size=32)
    g = embed_images(encoder, [dataset / p for p in gallery["location"]], image_size=32)
    best = (q @ g.T).argmax(dim=1).numpy()
    hits = gallery["location_id"].to_numpy()[best] == queries["location_id"].to_numpy()
    assert metrics["recall@1"] == pytest.approx(hits.mean())
    recomputed = recompute_metrics(out)
    assert recomputed["recall@1"] == metrics["recall@1"]
    assert recomputed["by_scale"] == metrics["by_scale"]
    layers = {name for name, _ in pyogrio.list_layers(out / "results.gpkg")}
    assert layers == {"queries", "predictions", "errors", "gallery", "layer_styles"}

    # The calibration is fitted on the training location's view only: no query leaks into it.
    calibration = metrics["calibration"]
    assert calibration["fitted_view_ids"] == ["uav_L2_80"] and calibration["fitted_views"] == 1
    assert not set(calibration["fitted_view_ids"]) & set(queries["query_id"])
    assert calibration["views"] == 3 and ">= 0.99" in calibration["rule"]
    # calibration.json holds the same curves, tied to this checkpoint, and localise takes it.
    from g2cl.model.checkpoint import file_sha256
    from g2cl.search.calibration import read_calibration

    saved = read_calibration(out / "calibration.json")
    assert saved.checkpoint_sha256 == file_sha256(checkpoint)
    assert {k: vars(v) for k, v in saved.curves.items()} == {
        float(k.removeprefix("within_").removesuffix("m")): v
        for k, v in calibration["curves"].items()}
    fixes = tmp_path / "fixes.csv"
    located = CliRunner().invoke(main, [
        "localise", str(dataset / queries["image"].iloc[0]), "--checkpoint", str(checkpoint),
        "--index", str(dataset), "--calibration", str(out / "calibration.json"), "--heading",
        "0", "--out", str(fixes), "--device", "cpu", "-q"])
    assert located.exit_code == 0, located.output
    row = pd.read_csv(fixes).iloc[0]
    sure = saved.probability(np.array([row["confidence"]]), 20.0)[0] >= 0.99
    assert row["confident"] == (sure and row["confidence"] >= saved.support
                                and row["confidence"] > saved.miss_ceiling)
    assert 0 < saved.support <= 1  # the one fitted view's confidence
    assert row["stage"] == ("retrieval" if row["confident"] else "none")

    again = CliRunner().invoke(main, args)
    assert again.exit_code == 1 and "pass --overwrite" in again.output
    assert CliRunner().invoke(main, args + ["--overwrite"]).exit_code == 0


def test_calibration_never_fits_on_the_query_split_and_is_right_by_hand():
    from g2cl.evaluation.calibration import calibration_split
    from g2cl.search.calibration import Calibration, fit_platt, reliability

    assert calibration_split({"train", "buffer", "test"}, "test") == "buffer"
    assert calibration_split({"train", "test"}, "test") == "train"
    assert calibration_split({"train", "test"}, "train") is None
    assert calibration_split({""}, None) is None
    # Views drawn from a known logistic curve: the fit finds it again.
    rng = np.random.default_rng(0)
    confidence = rng.uniform(0.01, 0.99, 20000)
    logit = np.log(confidence / (1 - confidence))
    hit = rng.uniform(size=confidence.size) < 1 / (1 + np.exp(-(2.0 * logit - 1.0)))
    curve = fit_platt(confidence, hit)
    assert (curve.a, curve.b) == pytest.approx((2.0, -1.0), abs=0.1)
    # Reliability by hand: bins [0, .5) and [.5, 1]; ECE = .5 * |.2 - .5| + .5 * |.8 - 1|.
    table, ece = reliability(np.array([0.2, 0.2, 0.8, 0.8]), np.array([True, False, True, True]),
                             bins=2)
    assert [(r["views"], r["predicted"], r["observed"]) for r in table] == [
        (2, pytest.approx(0.2), 0.5), (2, pytest.approx(0.8), 1.0)]
    assert ece == pytest.approx(0.5 * 0.3 + 0.5 * 0.2)
    # "Confident" is the 20 m curve at 0.99, and the block counts confident misses.
    fitted = Calibration.fit(confidence, np.where(hit, 1.0, 50.0), "by hand")
    block = fitted.block(np.array([0.999, 0.999, 0.2]), np.array([1.0, 30.0, 1.0]))
    assert block["confident_views"] == 2 and block["confident_beyond_20m"] == 1


def test_cli_evaluate_bad_inputs_are_one_line_errors(tmp_path):
    missing = str(tmp_path / "none.pt")
    result = CliRunner().invoke(main, ["evaluate", "--checkpoint", missing, "--index",
                                       str(tmp_path / "nowhere"), "--out", str(tmp_path / "e")])
    assert result.exit_code == 1 and "nowhere/index.gpkg: no index here" in result.output
    dataset = write_dataset(tmp_path / "data")
    result = CliRunner().invoke(main, ["evaluate", "--checkpoint", missing, "--index",
                                       str(dataset), "--out", str(tmp_path / "e")])
    assert result.exit_code == 1 and "none.pt: checkpoint not found" in result.output
    result = CliRunner().invoke(main, ["evaluate", "--checkpoint", missing, "--index",
                                       str(dataset), "--out", str(tmp_path / "e"),
                                       "--setting", "7"])
    assert result.exit_code == 1 and "--setting" in result.output  # a bad value


# --- flights of the query split: the `flights` block --------------------------------------------


def flown_dataset(root):
    """test_register's ground (240 m at 0.3 m): 50 m tiles 25 m apart, single views and two
    random flights from 50 m up. Every location is in the test split except those only the
    second flight visits, so the first flight is tracked and the second left out."""
    from rasterio.transform import from_origin

    from geotiles.cut import CutOptions, cut
    from geotiles.flight import FlightConfig, fly
    from geotiles.index import update_index
    from geotiles.simulate import SimulateConfig, simulate
    from tests.rasters import write_raster
    from tests.test_register import UTM, X0, Y0, scene

    ortho = write_raster(root / "ortho.tif", scene(0), UTM, from_origin(X0, Y0, 0.3, 0.3))
    data = root / "data"
    cut([ortho], data, CutOptions(scales=1, spacing_m=25.0, size_m=50.0, tile_px=32))
    simulate(ortho, data, SimulateConfig(altitudes_m=(50.0,), width_px=64, height_px=48))
    locations = read_index(data).locations
    update_index(data, locations=locations.assign(split="test"))
    before = data.with_name("before")  # the same index before any flight
    shutil.copytree(data, before)
    fly(ortho, data, FlightConfig(pattern="random", flights=2, frames=7, speed_m_s=8.0,
                                  altitude_m=50.0, width_px=64, height_px=48))
    frames = read_index(data).uav().query("sequence_id != ''")
    visited = frames.groupby("sequence_id")["location_id"].agg(set)
    only_second = visited["random-s0:001"] - visited["random-s0:000"]
    assert only_second, "the seed's second flight must visit a location of its own"
    split = np.where(locations["location_id"].isin(only_second), "train", "test")
    for directory in (data, before):
        update_index(directory, locations=locations.assign(split=split))
    return data, before


@pytest.mark.slow
def test_flights_block_is_what_track_gives_and_flights_csv_recomputes_it(tmp_path, checkpoint):
    from g2cl.deploy.engines import load_engine
    from g2cl.evaluation.evaluate import evaluate
    from g2cl.evaluation.flights import recompute_flights
    from g2cl.position.sequences import index_sequences
    from g2cl.position.track import track_sequences
    from g2cl.search.map import SearchMap

    torch.set_num_threads(1)
    data, before = flown_dataset(tmp_path)
    engine = load_engine(checkpoint)
    plain = evaluate(engine, read_index(before), tmp_path / "plain")
    assert "flights" not in plain and "flights" not in plain["files"]
    out = tmp_path / "eval"
    result = CliRunner().invoke(main, ["evaluate", "--checkpoint", str(checkpoint), "--index",
                                       str(data), "--out", str(out), "--device", "cpu", "-q"])
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / "metrics.json").read_text())
    block = metrics.pop("flights")
    # The single-view metrics are those of the index before it was flown.
    assert metrics.pop("files") == {**plain.pop("files"), "flights": "flights.csv"}
    assert metrics == json.loads(json.dumps(plain))

    assert block["left_out"] == ["random-s0:001"] and block["flights"] == 1
    assert block["stage"].startswith("retrieval") and block["settings"]["temperature"] == TAU
    # An independent `g2cl track` run over the same flight with the same checkpoint.
    flown = read_index(data)
    _, expected = track_sequences(engine, SearchMap.from_index(engine, flown),
                                  index_sequences(flown, ["random-s0:000"]))
    assert list(block["sequences"]) == ["random-s0:000"]
    assert block["settings"] == expected["settings"]
    for name, values in expected["sequences"]["random-s0:000"].items():
        for key, value in values.items():
            assert block["sequences"]["random-s0:000"][name][key] == pytest.approx(value), key

    # flights.csv alone gives the block back: by the project's recomputation, and by hand
    # with pyproj from the written positions.
    assert json.loads(json.dumps(recompute_flights(out))) == {
        "sequences": block["sequences"], "all": block["all"]}
    frames = pd.read_csv(out / "flights.csv")
    assert len(frames) == block["frames"] == 7 and frames["frame"].tolist() == list(range(7))
    for name in ("raw", "filtered", "smoothed"):
        errors = np.array([sphere_m((r[f"{name}_lon"], r[f"{name}_lat"]),
                                    (r["true_lon"], r["true_lat"])) for _, r in frames.iterrows()])
        assert frames[f"{name}_error_m"].to_numpy() == pytest.approx(errors, abs=1e-3)
        written = block["sequences"]["random-s0:000"][name]
        assert written["max_m"] == pytest.approx(errors.max(), abs=1e-3)
        assert written["median_m"] == pytest.approx(np.median(errors), abs=1e-3)
        for m in (5, 10, 20):
            assert written[f"within_{m}m"] == pytest.approx(np.mean(errors <= m))
        assert written["worst_after_5_m"] == pytest.approx(errors[5:].max(), abs=1e-3)
        near = np.flatnonzero(errors <= 10)
        assert written["time_to_10m_s"] == (frames["time_s"][near[0]] if len(near) else None)
        assert block["all"][name]["max_m"] == pytest.approx(errors.max(), abs=1e-3)
