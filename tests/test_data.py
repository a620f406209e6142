"""The data pipeline: one resize for training and evaluation, the decoded-image cache, tensor
augmentation, the pair tables, and embedding, each against an independent computation (PIL's
own resize, numpy formulas, the encoder called directly, counts worked out by hand)."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import pytest
import shapely
import torch
from PIL import Image

from g2cl.model.embed import embed_images, normalise
from g2cl.model.encoder import build_encoder
from g2cl.model.images import load_resized, resized_array
from g2cl.train.augment import AUGMENT_DRAWS, PAIR_DRAWS, augment
from g2cl.train.cache import build_image_cache
from g2cl.train.config import TrainConfig
from g2cl.train.pairs import pair_tables
from g2cl.train.sampler import draw_pairs
from geotiles.errors import InputError
from geotiles.index import make_locations, make_tiles, read_index, write_index
from geotiles.neighbours import compute_neighbours

GRID_STEP_DEG = 0.0002  # about 22 m between neighbouring locations
SCALES = (50, 100)
ALTITUDES = (80.0, 100.0)


pytestmark = pytest.mark.usefixtures("one_thread")


def location_pattern(rng: np.random.Generator, size: int) -> np.ndarray:
    """A blocky random picture: each location has its own, so retrieval is learnable."""
    blocks = rng.integers(0, 256, (4, 4, 3), dtype=np.uint8)
    return np.kron(blocks, np.ones((size // 4, size // 4, 1), dtype=np.uint8))


def make_dataset(directory: Path, *, rows: int = 4, columns: int = 5, image_px: int = 40,
                 splits: dict[int, str] | None = None, neighbours_k: int = 4,
                 seed: int = 0, epochs: tuple[str, ...] = ("2020",)) -> Path:
    """A tiny index on a grid of locations: per location one JPEG per satellite scale and per
    UAV altitude (the UAV views noisy copies of the location's picture), then its neighbours.

    ``splits`` maps location numbers to 'test' / 'buffer'; the rest are 'train'. None leaves
    the index unsplit. Each of ``epochs`` gets its own satellite tiles (a darker copy per epoch).
    """
    rng = np.random.default_rng(seed)
    directory.mkdir(parents=True, exist_ok=True)
    ids, lon, lat, split = [], [], [], []
    records, footprints = [], []
    for number in range(rows * columns):
        location_id = f"L{number:03d}"
        x, y = 10.0 + GRID_STEP_DEG * (number % columns), 45.0 + GRID_STEP_DEG * (number // columns)
        ids.append(location_id)
        lon.append(x)
        lat.append(y)
        split.append("" if splits is None else splits.get(number, "train"))
        picture = location_pattern(rng, image_px)
        views = [("satellite", scale, np.nan, epoch, (picture * (1 - 0.2 * order)).astype(np.uint8))
                 for order, epoch in enumerate(epochs) for scale in SCALES]
        for altitude in ALTITUDES:
            noise = rng.integers(-25, 26, picture.shape)
            views.append(("uav", None, altitude, epochs[0],
                          np.clip(picture + noise, 0, 255).astype(np.uint8)))
        for platform, scale, altitude, epoch, pixels in views:
            suffix = "" if epoch == epochs[0] else f"_{epoch}"
            name = f"{location_id}_{platform}_{scale or int(altitude)}{suffix}.jpg"
            Image.fromarray(pixels).save(directory / name, quality=95)
            records.append({"tile_id": name[:-4], "location_id": location_id, "platform": platform,
                            "scale": scale, "epoch": epoch, "altitude_m": altitude,
                            "lon": x, "lat": y, "location": name})
            footprints.append(shapely.box(x - 1e-4, y - 1e-4, x + 1e-4, y + 1e-4))
    locations = make_locations(ids, lon, lat, split)
    write_index(directory, locations, make_tiles(records, footprints), {"made_by": "test"})
    compute_neighbours(directory, neighbours_k)
    return directory


# --- resizing -----------------------------------------------------------------------------------


def test_resize_is_pils_bilinear_resize_to_a_square(tmp_path):
    pixels = np.random.default_rng(1).integers(0, 256, (30, 50, 3), dtype=np.uint8)
    Image.fromarray(pixels).save(tmp_path / "a.png")
    expected = np.asarray(Image.fromarray(pixels).resize((24, 24), Image.Resampling.BILINEAR))
    assert np.array_equal(load_resized(tmp_path / "a.png", 24), expected)


def test_jpeg_draft_decoding_stays_close_to_a_full_decode(tmp_path):
    # A smooth picture, so that JPEG loss and the reduced-scale decode stay small.
    y, x = np.mgrid[0:800, 0:1200]
    pixels = np.stack([x * 255 // 1200, y * 255 // 800, (x + y) * 255 // 2000], axis=2)
    Image.fromarray(pixels.astype(np.uint8)).save(tmp_path / "big.jpg", quality=95)
    with Image.open(tmp_path / "big.jpg") as image:
        full = np.asarray(image.convert("RGB").resize((64, 64), Image.Resampling.BILINEAR))
    drafted = load_resized(tmp_path / "big.jpg", 64)
    assert drafted.shape == (64, 64, 3) and drafted.dtype == np.uint8
    assert np.abs(drafted.astype(int) - full.astype(int)).mean() < 2.0


def test_unreadable_image_is_an_input_error_naming_it(tmp_path):
    (tmp_path / "bad.jpg").write_bytes(b"not a jpeg")
    with pytest.raises(InputError, match="bad.jpg"):
        load_resized(tmp_path / "bad.jpg", 16)


def _as_fed(encoder, image: Image.Image, size: int) -> torch.Tensor:
    """(3, S, S): the image resized as training resizes it and normalised with the encoder's
    statistics."""
    pixels = torch.from_numpy(resized_array(image, size)).permute(2, 0, 1)
    return normalise(pixels[None], encoder.mean, encoder.std)[0]


def test_resized_images_are_normalised_with_the_encoders_statistics():
    encoder = build_encoder("mobilenet_v2", "random")
    pixels = np.random.default_rng(2).integers(0, 256, (20, 20, 3), dtype=np.uint8)
    image = Image.fromarray(pixels)
    resized = np.asarray(image.resize((32, 32), Image.Resampling.BILINEAR)) / 255.0
    expected = (resized - np.array(encoder.mean)) / np.array(encoder.std)
    result = _as_fed(encoder, image, 32)
    assert result.shape == (3, 32, 32)
    assert np.allclose(result.numpy(), expected.transpose(2, 0, 1), atol=1e-6)


# --- the cache ----------------------------------------------------------------------------------


def write_images(directory: Path, count: int, px: int = 20) -> list[Path]:
    rng = np.random.default_rng(3)
    paths = []
    for number in range(count):
        path = directory / f"img{number}.png"
        Image.fromarray(rng.integers(0, 256, (px, px + 4, 3), dtype=np.uint8)).save(path)
        paths.append(path)
    return paths


def test_cache_holds_each_image_resized_and_is_reused(tmp_path):
    paths = write_images(tmp_path, 5)
    cache = build_image_cache(paths, 16, tmp_path / "cache", workers=2)
    assert cache.shape == (5, 16, 16, 3)
    for row, path in enumerate(paths):
        assert np.array_equal(cache[row], load_resized(path, 16))
    (written,) = (tmp_path / "cache").iterdir()
    stamp = written.stat().st_mtime_ns
    again = build_image_cache(paths, 16, tmp_path / "cache")
    assert written.stat().st_mtime_ns == stamp and np.array_equal(again, cache)


def test_changed_image_or_size_gives_a_new_cache(tmp_path):
    paths = write_images(tmp_path, 3)
    build_image_cache(paths, 16, tmp_path / "cache")
    build_image_cache(paths, 8, tmp_path / "cache")
    Image.fromarray(np.zeros((20, 24, 3), np.uint8)).save(paths[1])
    os.utime(paths[1], ns=(1, 1))  # a different mtime even on a coarse clock
    rebuilt = build_image_cache(paths, 16, tmp_path / "cache")
    assert len(list((tmp_path / "cache").iterdir())) == 3
    assert not rebuilt[1].any()


def test_failed_cache_build_leaves_nothing_behind(tmp_path):
    paths = write_images(tmp_path, 3)
    paths[2].write_bytes(b"broken")
    with pytest.raises(InputError, match="img2.png"):
        build_image_cache(paths, 16, tmp_path / "cache")
    assert list((tmp_path / "cache").iterdir()) == []


# --- augmentation -------------------------------------------------------------------------------


def uint8_images(count: int, px: int = 6) -> torch.Tensor:
    return torch.from_numpy(np.random.default_rng(4).integers(0, 256, (count, 3, px, px),
                                                              dtype=np.uint8))


def no_pair_change(count: int) -> torch.Tensor:
    return torch.ones(count, PAIR_DRAWS)  # first draw 1 >= any probability: pair left as is


def test_augment_with_probability_zero_only_scales_to_unit_range():
    images = uint8_images(3)
    generator = torch.Generator().manual_seed(0)
    result = augment(images, torch.rand(3, PAIR_DRAWS, generator=generator),
                     torch.rand(3, AUGMENT_DRAWS, generator=generator), probability=0.0,
                     jitter=0.4, shift=0.1, turn_deg=10, scale=0.1)
    assert torch.allclose(result, images.float() / 255, rtol=0, atol=1e-6)


def test_heading_doubt_turns_every_view_by_its_draw_whatever_probability_chose():
    """augment's doubt turn: (2 draw - 1) x degrees about the centre, on every image (here
    probability 0 leaves everything else alone). Truth: at 90 deg a draw of 1 or 0 is an exact
    quarter turn one way or the other, and a draw of 1/2 no turn at all."""
    images = uint8_images(3)
    x = images.float() / 255
    turned = augment(images, no_pair_change(3), torch.rand(3, AUGMENT_DRAWS), probability=0.0,
                     jitter=0.4, doubt=(torch.tensor([0.5, 1.0, 0.0]), 90.0))
    assert torch.allclose(turned[0], x[0], atol=1e-5)
    quarter = [torch.rot90(x[1], k, dims=(-2, -1)) for k in (1, -1)]
    one_way = min(range(2), key=lambda k: (turned[1] - quarter[k]).abs().max().item())
    assert torch.allclose(turned[1], quarter[one_way], atol=1e-4)
    assert torch.allclose(turned[2], torch.rot90(x[2], 1 if one_way == 1 else -1, dims=(-2, -1)),
                          atol=1e-4)
    assert (turned[1] - x[1]).abs().mean() > 0.05  # the images are not symmetric


def test_augment_jitters_as_the_formulas_say():
    images = uint8_images(2)
    # image 0: augmented with factors 1 (no change); image 1: brightness 1.2, contrast 0.8,
    # saturation 1.1 (draws 0.75, 0.25, 0.625 with jitter 0.4). No pair change, no similarity.
    draws = torch.tensor([[0.0, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5],
                          [0.0, 0.75, 0.25, 0.625, 0.5, 0.5, 0.5, 0.5]], dtype=torch.float64)
    result = augment(images, no_pair_change(2), draws, probability=0.5, jitter=0.4).double().numpy()
    x = images.double().numpy() / 255
    assert np.allclose(result[0], x[0], atol=1e-6)

    def luma(a):
        return 0.299 * a[0:1] + 0.587 * a[1:2] + 0.114 * a[2:3]

    expected = np.clip(x[1] * 1.2, 0, 1)
    mean_grey = luma(expected).mean()
    expected = np.clip((expected - mean_grey) * 0.8 + mean_grey, 0, 1)
    grey = luma(expected)
    expected = np.clip((expected - grey) * 1.1 + grey, 0, 1)
    assert np.allclose(result[1], expected, atol=1e-5)


def test_pair_mirror_and_quarter_turns_follow_the_draws():
    images = uint8_images(3)
    x = images.float() / 255
    pair = torch.tensor([[0.0, 0.1, 0.0],     # mirrored left-right, no turn
                         [0.0, 0.9, 0.3],     # one quarter turn (counter-clockwise, rot90)
                         [0.0, 0.1, 0.8]])    # mirrored, then three quarter turns
    unchanged = torch.full((3, AUGMENT_DRAWS), 0.5)
    unchanged[:, 0] = 1.0
    result = augment(images, pair, unchanged, probability=0.5, jitter=0.4)
    assert torch.allclose(result[0], x[0].flip(-1))
    assert torch.allclose(result[1], x[1].rot90(1, dims=(-2, -1)))
    assert torch.allclose(result[2], x[2].flip(-1).rot90(3, dims=(-2, -1)))


def bright_corner_pair(px: int = 32) -> tuple[torch.Tensor, torch.Tensor]:
    """A satellite tile and a UAV view of one place, dark but for a bright top-left corner;
    the view a little brighter and noisier, as another sensor would see it."""
    rng = np.random.default_rng(7)
    tile = np.full((3, px, px), 40, np.uint8)
    tile[:, : px // 4, : px // 4] = 230
    view = np.clip(tile.astype(int) + 15 + rng.integers(-10, 11, tile.shape), 0, 255)
    return torch.from_numpy(tile[None]), torch.from_numpy(view.astype(np.uint8)[None])


def bright_quadrant(image: torch.Tensor) -> tuple[int, int]:
    grey = image.mean(dim=0)
    half = grey.shape[-1] // 2
    quadrants = grey.reshape(2, half, 2, half).mean(dim=(1, 3))
    return divmod(int(quadrants.argmax()), 2)


def test_pair_geometry_keeps_both_sides_alike():
    """Over many draws (all 8 mirrors and turns, each side with its own small similarity and
    colour) the bright corner lies in the same quadrant of the tile and of the view."""
    tile, view = bright_corner_pair()
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(64):
        pair = torch.from_numpy(rng.random((1, PAIR_DRAWS), dtype=np.float32))
        sides = [augment(image, pair, torch.from_numpy(rng.random((1, AUGMENT_DRAWS),
                                                                  dtype=np.float32)),
                         probability=1.0, jitter=0.2, shift=0.04, turn_deg=5.0, scale=0.06)[0]
                 for image in (tile, view)]
        corner = bright_quadrant(sides[0])
        assert bright_quadrant(sides[1]) == corner
        seen.add(corner)
    assert seen == {(0, 0), (0, 1), (1, 0), (1, 1)}  # the pair draws did move the corner


def test_small_similarity_shifts_by_the_drawn_share_of_the_side():
    # A vertical bright bar at column 8 of 32; a shift draw of 1.0 with shift 0.125 moves the
    # content left by 0.125 x 32 = 4 pixels (affine_grid samples the input at x + 2 s).
    image = torch.zeros(1, 3, 32, 32, dtype=torch.uint8)
    image[..., 8] = 255
    draws = torch.tensor([[0.0, 0.5, 0.5, 0.5, 1.0, 0.5, 0.5, 0.5]])
    moved = augment(image, no_pair_change(1), draws, probability=1.0, jitter=0.0, shift=0.125)
    assert int(moved[0, 0].mean(dim=0).argmax()) == 4
    turned = augment(image, no_pair_change(1), torch.tensor([[0.0, 0.5, 0.5, 0.5, 0.5, 0.5, 1.0,
                                                              0.5]]),
                     probability=1.0, jitter=0.0, turn_deg=5.0)
    # Turned 5 degrees about the centre: the bar's column changes by about tan(5 deg) x 15.5 px
    # between the top and the bottom row.
    top, bottom = int(turned[0, 0, 0].argmax()), int(turned[0, 0, -1].argmax())
    assert abs(top - bottom) in (2, 3)


# --- pair tables --------------------------------------------------------------------------------


def test_pair_tables_of_a_split_index(tmp_path):
    make_dataset(tmp_path / "d", splits={0: "test", 1: "test", 2: "buffer"})
    index = read_index(tmp_path / "d")
    tables = pair_tables(index, TrainConfig(index=str(tmp_path / "d")))
    assert list(tables.train_rows) == list(range(3, 20))
    # Cached: 40 satellite tiles + UAV views of the 17 train locations. No 'val': no validation
    # queries, and the views of test (and buffer) are never read.
    assert len(tables.images) == 40 + 2 * 17
    assert len(tables.gallery_images) == 40 and set(tables.gallery_rows) == set(range(20))
    assert not tables.has_validation and len(tables.query_rows) == 0
    for row in (0, 5):  # a test location's tiles are in the gallery
        names = {tables.images[i].name for i in tables.satellite_of[row]}
        assert names == {f"L{row:03d}_satellite_{s}.jpg" for s in SCALES}
    names = {tables.images[i].name for i in tables.uav_of[5]}
    assert names == {f"L005_uav_{int(a)}.jpg" for a in ALTITUDES}
    assert all(len(tables.uav_of[row]) == 0 for row in (0, 1, 2))
    assert np.allclose(tables.lonlat[7], [10.0 + 2 * GRID_STEP_DEG, 45.0 + GRID_STEP_DEG])


def test_pair_tables_filters_and_unsplit_index(tmp_path):
    make_dataset(tmp_path / "d")
    index = read_index(tmp_path / "d")
    config = TrainConfig(index=str(tmp_path / "d"), scales=(100,), altitudes=(80.0,))
    tables = pair_tables(index, config)
    assert len(tables.train_rows) == 20 and not tables.has_validation
    assert all(tables.images[s[0]].name.endswith("_satellite_100.jpg") and len(s) == 1
               for s in tables.satellite_of)
    assert all(tables.images[u[0]].name.endswith("_uav_80.jpg") and len(u) == 1
               for u in tables.uav_of)
    with pytest.raises(InputError, match="no training location"):
        pair_tables(index, dataclasses.replace(config, altitudes=(55.0,)))


def test_pair_tables_apply_the_denseuav_setting(tmp_path):
    make_dataset(tmp_path / "d")
    index = read_index(tmp_path / "d")
    biggest = pair_tables(index, TrainConfig(index=str(tmp_path / "d"), setting=6))
    assert len(biggest.gallery_images) == 20
    assert all(biggest.images[i].name.endswith("_satellite_100.jpg")
               for i in biggest.gallery_images)
    with pytest.raises(InputError, match="three scales") as raised:
        pair_tables(index, TrainConfig(index=str(tmp_path / "d"), setting=1))
    assert "index.gpkg" in str(raised.value)


def test_cross_epoch_pairs_draw_both_epochs_and_never_mix_locations(tmp_path):
    make_dataset(tmp_path / "d", epochs=("2018", "2020"))
    index = read_index(tmp_path / "d")
    tables = pair_tables(index, TrainConfig(index=str(tmp_path / "d")))
    location_of_image = np.empty(len(tables.images), dtype=np.int64)
    for row in range(len(tables.satellite_of)):
        location_of_image[tables.satellite_of[row]] = row
        location_of_image[tables.uav_of[row]] = row
    # The first epoch's files carry no date suffix (see make_dataset).
    epoch_of_file = {f"{i}": ("2020" if "_2020" in i.name else "2018") for i in tables.images}
    rng = np.random.default_rng(3)
    epochs_seen = {row: set() for row in tables.train_rows}
    for _ in range(20):
        batch = rng.choice(tables.train_rows, size=8, replace=False)
        satellite, uav, rows = draw_pairs(batch, tables.satellite_of, tables.uav_of, 2, rng,
                                          image_epoch=tables.image_epoch)
        assert np.array_equal(location_of_image[satellite], rows)  # a pair is one location
        assert np.array_equal(location_of_image[uav], rows)
        for first, second, row in zip(satellite[::2], satellite[1::2], rows[::2]):
            dates = {epoch_of_file[str(tables.images[i])] for i in (first, second)}
            assert dates == {"2018", "2020"}  # the two tiles of a location: both epochs
            epochs_seen[row] |= dates
    assert all(seen == {"2018", "2020"} for seen in epochs_seen.values() if seen)


# --- embedding ----------------------------------------------------------------------------------


def test_embed_images_equals_the_encoder_on_transformed_images(tmp_path):
    paths = write_images(tmp_path, 5)
    torch.manual_seed(0)
    encoder = build_encoder("mobilenet_v2", "random", embed_dim=8).eval()
    with torch.no_grad():
        expected = encoder(torch.stack([_as_fed(encoder, Image.open(p), 32) for p in paths]))
    result = embed_images(encoder, paths, image_size=32, batch_size=2)
    assert result.shape == (5, 8)
    assert torch.allclose(result, expected, atol=1e-5)


def test_resized_array_of_an_open_jpeg_matches_loading_it(tmp_path):
    pixels = location_pattern(np.random.default_rng(5), 40)
    Image.fromarray(pixels).save(tmp_path / "p.jpg")
    with Image.open(tmp_path / "p.jpg") as image:
        opened = resized_array(image, 16)
    assert np.array_equal(opened, load_resized(tmp_path / "p.jpg", 16))


def test_pair_tables_validate_on_val_and_never_read_test_views(tmp_path):
    make_dataset(tmp_path / "d", splits={0: "test", 1: "test", 2: "buffer", 3: "val"})
    tables = pair_tables(read_index(tmp_path / "d"), TrainConfig(index=str(tmp_path / "d")))
    assert sorted(tables.query_rows) == [3, 3]
    assert list(tables.train_rows) == list(range(4, 20))
    assert not any(tables.images[i].name.startswith(("L000_uav", "L001_uav"))
                   for i in range(len(tables.images)))
