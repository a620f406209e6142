"""Confidence and top locations on hand-made scores; `g2cl localise` on images and a GPS photo."""

import math

import numpy as np
import pandas as pd
import pytest
import torch
from click.testing import CliRunner
from pyproj import Geod

from g2cl.cli import main
from g2cl.position.localise import localise_features
from g2cl.position.photos import photo_poses
from g2cl.search.positions import first_of_location, location_confidence, top_locations
from tests.test_evaluate import (  # noqa: F401 (a fixture)
    RADIUS_M,
    checkpoint,
    write_dataset,
)
from tests.test_photos import write_photo


def test_confidence_softmaxes_the_best_score_of_each_location():
    locations = np.array([["A", "A", "B", "C"], ["A", "B", "A", "B"], ["A", "A", "A", "A"]])
    scores = np.array([[0.9, 0.85, 0.7, 0.5], [0.6, 0.6, 0.1, 0.0], [0.9, 0.8, 0.7, 0.6]])
    np.testing.assert_array_equal(first_of_location(locations), [
        [True, False, True, True], [True, True, False, False], [True, False, False, False]])
    confidence = location_confidence(locations, scores, temperature=0.1)
    # Row 1: A 0.9, B 0.7, C 0.5 -> 1 / (1 + e^-2 + e^-4); A's second image does not count.
    # Row 2: A and B tie at 0.6 -> 1/2. Row 3: one location only -> 1.
    np.testing.assert_allclose(confidence, [1 / (1 + math.exp(-2) + math.exp(-4)), 0.5, 1.0])
    # Only the first k images are looked at: with k = 2 row 1 holds A alone.
    assert location_confidence(locations, scores, temperature=0.1, k=2)[0] == 1.0
    with pytest.raises(ValueError, match="temperature"):
        location_confidence(locations, scores, temperature=0.0)


def test_top_locations_are_distinct_and_padded():
    ids, best = top_locations(np.array([["A", "A", "B"], ["C", "C", "C"]]),
                              np.array([[0.9, 0.8, 0.5], [0.7, 0.6, 0.5]]), 2)
    assert ids.tolist() == [["A", "B"], ["C", ""]]
    np.testing.assert_array_equal(best, [[0.9, 0.5], [0.7, np.nan]])


def test_localise_features_estimates_from_the_best_tiles():
    gallery = pd.DataFrame({"tile_id": ["a1", "a2", "b1"], "location_id": ["A", "A", "B"],
                            "lon": [10.0, 10.0, 10.001], "lat": [50.0, 50.0, 50.0]})
    # One-hot gallery features, so each query's cosine with tile i is its entry i over its norm.
    query = np.array([[3.0, 0.0, 1.0], [0.0, 1.0, 2.0]], dtype=np.float32)
    table = localise_features(query, np.eye(3, dtype=np.float32), gallery, temperature=0.1,
                              top_k=2, refine_k=2)
    # Query 1: a1 (3) then b1 (1): b1 weighs exp(-gap / 0.1) against a1's 1 (softmax at the
    # temperature), the estimate lies that far between A and B on one parallel (the mean on the
    # sphere lies a hair poleward of the parallel: under 1e-9 degrees here, 0.1 mm).
    weight = math.exp(-(2 / math.sqrt(10)) / 0.1)
    assert table.loc[0, "lon"] == pytest.approx(10.0 + 0.001 * weight / (1 + weight), abs=1e-9)
    assert table.loc[0, "lat"] == pytest.approx(50.0, abs=1e-8)
    assert (table.loc[0, "location_1"], table.loc[0, "location_2"]) == ("A", "B")
    assert table.loc[0, "score_1"] == pytest.approx(3 / math.sqrt(10))
    # Query 2: b1 (2) then a2 (1).
    assert table.loc[1, "top1_tile_id"] == "b1" and table.loc[1, "location_1"] == "B"
    weight = math.exp(-(1 / math.sqrt(5)) / 0.1)
    assert table.loc[1, "lon"] == pytest.approx(10.0 + 0.001 / (1 + weight), abs=1e-9)
    gap = (2 - 1) / math.sqrt(5)
    assert table.loc[1, "confidence"] == pytest.approx(1 / (1 + math.exp(-gap / 0.1)))


def test_heading_of_a_photo_without_gps(tmp_path):
    from tests.test_photos import dji_xmp

    denied = write_photo(tmp_path / "denied.jpg", xmp=dji_xmp(GimbalYawDegree=-30))
    plain = write_photo(tmp_path / "plain.jpg")
    poses, times = photo_poses([denied, plain])
    assert times == ["2021-05-06T10:11:12"] * 2  # write_photo's DateTimeOriginal, as ISO 8601
    assert np.isnan(poses[:, :2]).all()  # no GPS in either
    assert poses[0, 2] == pytest.approx(330.0) and np.isnan(poses[1, 2])


def test_gps_positions_of_photos_and_of_images_without_gps(tmp_path):
    photo = write_photo(tmp_path / "drone.jpg", lon=7.00012, lat=45.00034)
    plain = write_photo(tmp_path / "plain.jpg")
    positions = photo_poses([photo, plain])[0][:, :2]
    np.testing.assert_allclose(positions[0], [7.00012, 45.00034], atol=1e-8)
    assert np.isnan(positions[1]).all()


@pytest.mark.slow
def test_cli_localise_images_and_a_gps_photo(tmp_path, checkpoint):  # noqa: F811
    from g2cl.model.checkpoint import load_model
    from g2cl.model.embed import embed_images
    from g2cl.search.queries import gallery_tiles
    from geotiles.index import read_index

    torch.set_num_threads(1)
    dataset = write_dataset(tmp_path / "data")
    gps_lon, gps_lat = 7.0001, 45.00002
    photo = write_photo(tmp_path / "photo.jpg", lon=gps_lon, lat=gps_lat, size=(48, 32))
    view = dataset / "uav_L1_80.jpg"
    out = tmp_path / "positions.csv"
    args = ["localise", "--checkpoint", str(checkpoint), "--index", str(dataset), "--out",
            str(out), "--refine-k", "1", "--top-k", "2", "--unrotated", "--device", "cpu", str(view),
            str(photo)]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert "photo.jpg" in result.output and "m from its GPS position" in result.output
    table = pd.read_csv(out, dtype={"location_1": str, "location_2": str})
    assert table["image"].tolist() == [str(view), str(photo)]

    # Independent truth: with --refine-k 1 the estimate is the centre of the tile of highest
    # dense cosine similarity.
    encoder, _ = load_model(checkpoint)
    gallery = gallery_tiles(read_index(dataset))
    g = embed_images(encoder, [dataset / p for p in gallery["location"]], image_size=32)
    q = embed_images(encoder, [view, photo], image_size=32)
    best = (q @ g.T).argmax(dim=1).numpy()
    np.testing.assert_allclose(table[["lon", "lat"]], gallery[["lon", "lat"]].to_numpy()[best],
                               atol=1e-9)
    assert table["location_1"].tolist() == gallery["location_id"].to_numpy()[best].tolist()
    assert ((table["confidence"] > 0) & (table["confidence"] <= 1)).all()
    assert np.isnan(table.loc[0, "error_m"])  # the simulated view has no GPS
    expected = Geod(a=RADIUS_M, b=RADIUS_M).inv(gps_lon, gps_lat, table.loc[1, "lon"],
                                                 table.loc[1, "lat"])[2]
    assert table.loc[1, "error_m"] == pytest.approx(expected, rel=1e-6)

    again = CliRunner().invoke(main, args)
    assert again.exit_code == 1 and "pass --overwrite" in again.output
    missing = CliRunner().invoke(main, args[:-2] + ["--overwrite", str(tmp_path / "nothing.jpg")])
    assert missing.exit_code == 1 and "nothing.jpg: no such image file" in missing.output


def test_a_folder_of_the_toolkits_own_views_is_localised_in_one_call(tmp_path, checkpoint):  # noqa: F811
    """Views an index holds carry their heading there: a north-up model localises them all in
    one call without --heading; a copy of one outside the index has none and is refused."""
    import shutil

    from geotiles.index import read_index, update_index

    torch.set_num_threads(1)
    dataset = write_dataset(tmp_path / "data")
    index = read_index(dataset)
    tiles = index.tiles.copy()
    uav = tiles["platform"] == "uav"
    tiles.loc[uav, "heading_deg"] = [30.0, 120.0, 210.0, 300.0][: int(uav.sum())]
    update_index(dataset, tiles=tiles)
    views = sorted(dataset.glob("uav_*.jpg"))
    out = tmp_path / "fixes.csv"
    result = CliRunner().invoke(main, ["localise", "--checkpoint", str(checkpoint), "--index",
                                       str(dataset), "--out", str(out), "--device", "cpu",
                                       *map(str, views)])
    assert result.exit_code == 0, result.output
    table = pd.read_csv(out)
    expected = tiles[uav].set_index("location")["heading_deg"]
    assert table["heading_deg"].tolist() == [expected[v.name] for v in views]
    stray = tmp_path / "elsewhere" / views[0].name
    stray.parent.mkdir()
    shutil.copy(views[0], stray)
    refused = CliRunner().invoke(main, ["localise", "--checkpoint", str(checkpoint), "--index",
                                        str(dataset), "--out", str(tmp_path / "stray.csv"),
                                        "--device", "cpu", str(stray)])
    assert refused.exit_code == 1 and "no usable heading" in refused.output
