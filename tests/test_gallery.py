"""Galleries: built once, then localise ranks as evaluate does; the prior radius; faiss against
exact search; a gallery of another model or a damaged one refused; fixes as GIS files."""

import hashlib
import itertools
import json

import numpy as np
import pandas as pd
import pyogrio
import pytest
import torch
from click.testing import CliRunner
from pyproj import Geod

from g2cl.cli import main
from g2cl.model.card import ModelCard
from g2cl.search.approximate import build_faiss, recall_at_1, rescore
from g2cl.search.calibration import read_calibration
from g2cl.search.gallery import EMBEDDINGS, META, read_gallery
from g2cl.search.map import SearchMap
from g2cl.search.retrieval import search
from geotiles.errors import InputError
from tests.test_evaluate import checkpoint, write_dataset  # noqa: F401 (a fixture)
from tests.test_photos import write_photo

WGS84 = Geod(ellps="WGS84")
QUERIES = ["uav_L0_100.jpg", "uav_L0_80.jpg", "uav_L1_80.jpg"]  # the test split's views


def invoke(args):
    result = CliRunner().invoke(main, [*args, "--device", "cpu"])
    assert result.exit_code == 0, result.output
    return result


@pytest.mark.slow
def test_gallery_then_localise_ranks_as_evaluate(tmp_path, checkpoint, one_thread):  # noqa: F811
    dataset = write_dataset(tmp_path / "data")
    gallery = tmp_path / "gallery"
    # A calibration sure of every retrieval, kept in the gallery: each image then has a fix.
    from g2cl.search.calibration import Calibration, Platt, write_calibration

    sure = tmp_path / "sure.json"
    write_calibration(Calibration({5.0: Platt(0.0, 10.0), 20.0: Platt(0.0, 10.0)}, "by hand", 0),
                      sure)
    built = invoke(["gallery", "build", "--checkpoint", str(checkpoint), "--index", str(dataset),
                    "--calibration", str(sure), "--out", str(gallery), "-q"])
    assert built.output == ""
    assert read_gallery(gallery).calibration == read_calibration(sure)
    meta = json.loads((gallery / META).read_text())
    card = meta["model_card"]
    assert card["checkpoint_sha256"] == hashlib.sha256(checkpoint.read_bytes()).hexdigest()
    assert meta["count"] == 6 and card["image_size"] == 32
    assert meta["model"] == str(checkpoint.resolve())
    invoke(["evaluate", "--checkpoint", str(checkpoint), "--index", str(dataset), "--out",
            str(tmp_path / "eval"), "-q"])
    rankings = pd.read_csv(tmp_path / "eval" / "rankings.csv")
    invoke(["evaluate", "--checkpoint", str(checkpoint), "--index", str(dataset), "--gallery",
            str(gallery), "--out", str(tmp_path / "eval-gallery"), "-q"])
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "eval-gallery" / "rankings.csv"), rankings)
    invoke(["evaluate", "--checkpoint", str(checkpoint), "--index", str(dataset), "--engine",
            "onnx", "--out", str(tmp_path / "eval-onnx"), "-q"])
    onnx_rankings = pd.read_csv(tmp_path / "eval-onnx" / "rankings.csv")
    assert onnx_rankings["tile_id"].tolist() == rankings["tile_id"].tolist()
    np.testing.assert_allclose(onnx_rankings["score"], rankings["score"], atol=1e-4)
    metrics = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    from_gallery = json.loads((tmp_path / "eval-gallery" / "metrics.json").read_text())
    assert from_gallery.pop("gallery").pop("folder") == str(gallery)
    metrics.pop("gallery")
    assert from_gallery == metrics
    first = rankings[rankings["rank"] == 1].set_index("query_id")

    images = [str(dataset / name) for name in QUERIES]
    fixes = {}
    for engine, suffix in (("torch", ".csv"), ("onnx", ".csv"), ("torch", ".geojson"),
                           ("torch", ".gpx"), ("torch", ".gpkg")):
        out = tmp_path / f"fixes-{engine}{suffix}"
        invoke(["localise", *images, "--checkpoint", str(checkpoint), "--gallery", str(gallery),
                "--engine", engine, "--unrotated", "--out", str(out), "-q"])
        fixes[engine, suffix] = out
    table = pd.read_csv(fixes["torch", ".csv"])
    tiles = pd.read_csv(gallery / "tiles.csv").set_index("tile_id")
    for row, name in zip(table.itertuples(), QUERIES):
        truth = first.loc[name[:-4]]
        assert row.top1_tile_id == truth["tile_id"]
        assert row.score_1 == pytest.approx(truth["score"], abs=1e-6)
        # The default estimate is the best tile's centre, not a weighted mean.
        assert (row.lon, row.lat) == pytest.approx((tiles.loc[row.top1_tile_id, "lon"],
                                                    tiles.loc[row.top1_tile_id, "lat"]), abs=1e-12)
        assert row.stage == "retrieval" and row.confident and 0 < row.confidence <= 1
        assert (row.fix_lon, row.fix_lat) == (row.lon, row.lat)
    onnx = pd.read_csv(fixes["onnx", ".csv"])
    assert onnx["top1_tile_id"].tolist() == table["top1_tile_id"].tolist()
    np.testing.assert_allclose(onnx["score_1"], table["score_1"], atol=1e-4)

    for suffix, layer in ((".geojson", None), (".gpkg", "fixes"), (".gpx", "waypoints")):
        back = pyogrio.read_dataframe(fixes["torch", suffix], layer=layer)
        np.testing.assert_allclose(back.geometry.x, table["lon"], atol=1e-9)
        np.testing.assert_allclose(back.geometry.y, table["lat"], atol=1e-9)
        confidence = back["ogr_confidence" if suffix == ".gpx" else "confidence"]
        np.testing.assert_allclose(confidence.astype(float), table["confidence"], rtol=1e-6)
        if suffix == ".gpx":
            assert back["name"].tolist() == QUERIES
            assert back["desc"].str.startswith("retrieval fix, confidence").all()
        else:
            assert back["top1_tile_id"].tolist() == table["top1_tile_id"].tolist()
    # A damaged calibration in gallery.json is refused on read, naming the file.
    meta = json.loads((gallery / META).read_text())
    meta["calibration"]["curves"]["within_20m"]["a"] = float("nan")
    (gallery / META).write_text(json.dumps(meta))
    with pytest.raises(InputError, match="gallery.json: calibration: curve within_20m"):
        read_gallery(gallery)


@pytest.mark.slow
def test_gallery_refuses_another_model_and_warns_of_far_photos(tmp_path, checkpoint,  # noqa: F811
                                                                one_thread):
    from g2cl.model.encoder import build_encoder
    from g2cl.train.checkpoints import (
        capture_rng_state,
        load_checkpoint,
        save_checkpoint,
    )

    dataset = write_dataset(tmp_path / "data")
    gallery = tmp_path / "gallery"
    built = invoke(["gallery", "build", "--checkpoint", str(checkpoint), "--index", str(dataset),
                    "--out", str(gallery), "--float16", "--faiss", "hnsw"])
    assert "faiss hnsw: Recall@1 vs exact 1.0000" in built.output
    assert read_gallery(gallery).embeddings.dtype == np.float16

    torch.manual_seed(1)
    other = build_encoder("mobilenet_v2", "random")
    optimizer = torch.optim.AdamW(other.parameters())
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 1.0)
    other_path = save_checkpoint(tmp_path / "other.pt", model=other, optimizer=optimizer,
                                 scheduler=scheduler, epoch=1,
                                 config=load_checkpoint(checkpoint)["config"],
                                 rng_state=capture_rng_state(), metrics={})
    refused = CliRunner().invoke(main, ["localise", str(dataset / QUERIES[0]), "--checkpoint",
                                        str(other_path), "--gallery", str(gallery), "--unrotated",
                                        "--out", str(tmp_path / "x.csv")])
    assert refused.exit_code == 1 and "was built with another model" in refused.output
    assert not (tmp_path / "x.csv").exists()

    (tmp_path / "photos").mkdir()
    far = write_photo(tmp_path / "photos" / "sydney.jpg", lon=151.2, lat=-33.9, size=(48, 32))
    near = write_photo(tmp_path / "photos" / "here.jpg", lon=7.0001, lat=45.0, size=(48, 32))
    result = CliRunner().invoke(main, ["localise", str(tmp_path / "photos"), "--checkpoint",
                                       str(checkpoint), "--gallery", str(gallery), "--heading",
                                       "30", "--out", str(tmp_path / "p.csv"), "-q"])
    assert result.exit_code == 0, result.output
    warnings = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(warnings) == 2 and str(far) in warnings[0] and "outside the gallery" in warnings[0]
    assert warnings[1].startswith("Warning: no calibration: 2 of 2 images")
    expected_km = WGS84.inv(151.2, -33.9, 7.0, 45.0)[2] / 1000
    assert float(warnings[0].split(", ")[-1].split(" km")[0]) == pytest.approx(expected_km, rel=0.01)
    table = pd.read_csv(tmp_path / "p.csv")
    assert table["image"].tolist() == [str(near), str(far)]
    assert (table["heading_deg"] == 30).all()
    assert table["hfov_deg"].iloc[0] == pytest.approx(
        np.degrees(2 * np.arctan(43.27 * 0.8 / 2 / 20)))  # write_photo's 35 mm focal length: 20


CARD = ModelCard(backbone="mobilenet_v2", embed_dim=16, image_size=32, tau=0.1)


def synthetic_map(count=400, dim=16, seed=0) -> SearchMap:
    """Tiles on a meridian 10 m apart, random unit embeddings."""
    rng = np.random.default_rng(seed)
    lat = 45.0 + np.arange(count) * 10 / 111_132
    tiles = pd.DataFrame({"tile_id": [f"t{i}" for i in range(count)],
                          "location_id": [f"L{i}" for i in range(count)],
                          "lon": np.full(count, 7.0), "lat": lat})
    embeddings = rng.standard_normal((count, dim)).astype(np.float32)
    embeddings /= np.linalg.norm(embeddings, axis=1, keepdims=True)
    return SearchMap(tiles, embeddings, CARD)


def test_the_prior_radius_excludes_what_lies_outside(tmp_path):
    gallery = synthetic_map()
    near, radius = (7.0, gallery.tiles["lat"].iloc[100]), 205.0
    # Each query is the embedding of a tile outside the radius: unrestricted, it finds that tile.
    outside = np.array([10, 300, 399])
    queries = gallery.embeddings[outside] + 0.01
    assert gallery.search(queries, 1).indices[:, 0].tolist() == outside.tolist()
    found = gallery.search(queries, 5, near=near, radius_m=radius)
    distance = WGS84.inv(np.full(400, 7.0), np.full(400, near[1]), gallery.tiles["lon"],
                         gallery.tiles["lat"])[2]
    inside = np.flatnonzero(distance <= radius)
    assert inside.tolist() == list(range(80, 121))  # 20 tiles of 10 m either side
    assert np.isin(found.indices, inside).all()
    # Independent truth: brute force over the tiles inside, by dot product.
    unit = queries / np.linalg.norm(queries, axis=1, keepdims=True)
    best = inside[np.argsort(-(unit @ gallery.embeddings[inside].T), axis=1)[:, :5]]
    np.testing.assert_array_equal(found.indices, best)
    with pytest.raises(InputError, match="no gallery tile within 1 m"):
        gallery.search(queries, 5, near=(8.0, 45.0), radius_m=1.0)


@pytest.mark.parametrize("kind", ["hnsw", "ivfpq"])
def test_faiss_candidates_rescored_against_exact(kind):
    rng = np.random.default_rng(3)
    # Unit vectors near 40 cluster centres: the low intrinsic dimension of real embeddings.
    centres = rng.standard_normal((40, 32))
    features = (centres[rng.integers(0, 40, 5000)] + 0.3 * rng.standard_normal((5000, 32)))
    features = (features / np.linalg.norm(features, axis=1, keepdims=True)).astype(np.float32)
    index = build_faiss(features, kind)
    recall, queries = recall_at_1(index, features, queries=300)
    assert queries == 300 and recall >= 0.95
    # With every gallery row as a candidate, re-scoring is exact search.
    probe = features[:20] + 0.05
    everything = np.tile(np.arange(len(features)), (20, 1))
    exact = search(probe, features, 5)
    rescored = rescore(probe, features, everything, 5)
    np.testing.assert_array_equal(rescored.indices, exact.indices)
    np.testing.assert_allclose(rescored.scores, exact.scores, atol=1e-6)


def test_a_damaged_gallery_is_refused(tmp_path, checkpoint, one_thread):  # noqa: F811
    from g2cl.deploy.engines import load_engine
    from g2cl.search.gallery import build_gallery
    from geotiles.index import read_index

    dataset = write_dataset(tmp_path / "data")
    engine = load_engine(checkpoint)
    build_gallery(engine, read_index(dataset), tmp_path / "g")
    saved = read_gallery(tmp_path / "g")
    assert saved.embeddings.shape == (6, 1280) and saved.card == engine.card
    raw = bytearray((tmp_path / "g" / EMBEDDINGS).read_bytes())
    raw[-7] ^= 0xFF
    (tmp_path / "g" / EMBEDDINGS).write_bytes(bytes(raw))
    with pytest.raises(InputError, match="embeddings.npy: gallery file is damaged"):
        read_gallery(tmp_path / "g")
    (tmp_path / "g" / META).write_text("{not json")
    with pytest.raises(InputError, match="gallery.json: corrupt gallery metadata"):
        read_gallery(tmp_path / "g")


def test_the_cell_prefilter_keeps_exactly_what_a_full_scan_keeps():
    """Tile centres clustered at a mid latitude, across the antimeridian and around a pole;
    radii from metres to thousands of km: the cells give the full scan's rows, and the search
    its results."""
    from g2cl.search.cells import LonLatCells
    from geotiles.geodesy import haversine_m

    rng = np.random.default_rng(7)
    lon = np.concatenate([rng.uniform(10, 10.05, 3000), rng.uniform(179.97, 180.03, 1000),
                          rng.uniform(-180, 180, 1000)])
    lat = np.concatenate([rng.uniform(45, 45.03, 3000), rng.uniform(-0.02, 0.02, 1000),
                          rng.uniform(89.9, 90, 1000)])
    lon = (lon + 180) % 360 - 180
    cells = LonLatCells(lon, lat)
    centres = [(10.02, 45.01), (179.999, 0.0), (-179.99, 0.01), (0.0, 89.95), (10.0, 45.0)]
    across = 0
    for (x, y), radius in itertools.product(centres, [5.0, 50.0, 300.0, 2000.0, 8e6]):
        x, y = x + rng.uniform(-1e-3, 1e-3), min(90.0, y + rng.uniform(-1e-3, 1e-3))
        full = np.flatnonzero(haversine_m(lon, lat, x, y) <= radius)
        np.testing.assert_array_equal(cells.within(x, y, radius), full)
        if radius < 1e6:  # the box, not the whole grid: the point of the cells
            assert len(cells.candidates(x, y, radius)) < len(lon)
        if abs(x) > 170 and radius == 2000.0:
            across += min((lon[full] > 0).sum(), (lon[full] < 0).sum())
    assert across > 100  # the antimeridian cases did find tiles on both sides

    tiles = pd.DataFrame({"tile_id": [f"t{i}" for i in range(len(lon))], "lon": lon, "lat": lat})
    embeddings = rng.standard_normal((len(lon), 16)).astype(np.float32)
    gallery = SearchMap(tiles, embeddings, CARD)
    queries = rng.standard_normal((3, 16)).astype(np.float32)
    near, radius = (10.02, 45.01), 800.0
    found = gallery.search(queries, 5, near=near, radius_m=radius)
    inside = np.flatnonzero(haversine_m(lon, lat, *near) <= radius)
    expected = search(queries, embeddings[inside], 5)
    np.testing.assert_array_equal(found.indices, inside[expected.indices])
    np.testing.assert_array_equal(found.scores, expected.scores)
