"""Turning UAV views north-up by their heading, the way satellite tiles are oriented."""

from __future__ import annotations

import numpy as np
import rasterio
from PIL import Image
from rasterio.transform import from_origin

from g2cl.model.images import north_up, resized_array
from geotiles.appearance import AppearanceRanges
from geotiles.index import make_locations, make_tiles, read_index, write_index
from geotiles.simulate import SimulateConfig, simulate
from tests.rasters import write_raster


def _texture(width, height, seed=0):
    rng = np.random.default_rng(seed)
    coarse = rng.integers(0, 256, (height // 8, width // 8, 3), dtype=np.uint8)
    return np.asarray(Image.fromarray(coarse).resize((width, height), Image.Resampling.BILINEAR))


def test_a_view_facing_east_turned_north_up_is_the_north_up_view():
    ground = Image.fromarray(_texture(400, 300))  # north up, east to the right
    facing_east = ground.rotate(90, expand=True)  # the top edge now shows what lies east
    assert facing_east.size == (300, 400)
    expected = np.asarray(north_up(ground, 0.0), np.float32)
    turned = np.asarray(north_up(facing_east, 90.0), np.float32)
    assert turned.shape == expected.shape == (212, 212, 3)
    assert np.abs(turned - expected).mean() < 3
    wrong_way = np.asarray(north_up(facing_east, -90.0), np.float32)
    assert np.abs(wrong_way - expected).mean() > 20


def test_resized_array_turns_only_when_given_a_heading():
    image = Image.fromarray(_texture(160, 120))
    plain = resized_array(image, 32)
    assert np.array_equal(plain, resized_array(image, 32, float("nan")))
    assert not np.array_equal(plain, resized_array(image, 32, 30.0))


def test_simulated_views_of_any_heading_agree_once_north_up(tmp_path):
    """geotiles simulate's heading convention and north_up's agree."""
    pixels = np.moveaxis(_texture(800, 800, seed=3), -1, 0)
    ortho = write_raster(tmp_path / "ortho.tif", pixels, "EPSG:32633", from_origin(500000, 5200000, 0.25, 0.25))
    with rasterio.open(ortho) as src:
        from pyproj import Transformer

        lon, lat = Transformer.from_crs(src.crs, "EPSG:4326", always_xy=True).transform(500100, 5199900)
    neutral = AppearanceRanges(exposure_stops=(0, 0), contrast=(1, 1), temperature=(0, 0), haze=(0, 0),
                               blur_sigma_px=(0, 0), jpeg_quality=(95, 95))
    crops = {}
    for heading in (0.0, 90.0, 225.0):
        config = SimulateConfig(altitudes_m=(40.0,), width_px=160, height_px=120, heading_deg=heading,
                                max_tilt_deg=0.0, appearance=neutral)
        out = tmp_path / f"h{heading:.0f}"
        out.mkdir()
        write_index(out, make_locations(["a"], [lon], [lat]), make_tiles([], []), {})
        simulate(ortho, out, config)
        view = read_index(out).uav().iloc[0]
        assert view["heading_deg"] == heading
        with Image.open(read_index(out).image_path(view["location"])) as image:
            crops[heading] = resized_array(image, 48, heading).astype(np.float32)
    assert np.abs(crops[90.0] - crops[0.0]).mean() < 8
    assert np.abs(crops[225.0] - crops[0.0]).mean() < 8
    east = read_index(tmp_path / "h90")
    with Image.open(east.image_path(east.uav().iloc[0]["location"])) as image:
        unturned = resized_array(image, 48).astype(np.float32)
    assert np.abs(unturned - crops[0.0]).mean() > 2 * np.abs(crops[90.0] - crops[0.0]).mean()


def test_quarter_turns_of_one_file_are_made_once_and_match_their_own_resampling(tmp_path,
                                                                               monkeypatch):
    """load_resized_rows: a run of one file is opened once and each family of bearings a quarter
    turn apart resampled once; each square agrees with load_resized at its own bearing (PIL's
    own rotation), exactly for a half turn or no turn."""
    from g2cl.model import images as images_module

    for name, (width, height) in {"even": (160, 120), "odd": (161, 117)}.items():
        Image.fromarray(_texture(width, height, seed=len(name))).save(tmp_path / f"{name}.png")
    Image.fromarray(_texture(400, 300, seed=9)).save(tmp_path / "photo.jpg", quality=90)
    paths = ([tmp_path / "even.png"] * 5 + [tmp_path / "odd.png"] * 4 + [tmp_path / "even.png"]
             + [tmp_path / "photo.jpg"] * 3)
    headings = np.array([10.0, 100.0, 190.0, 280.0, 55.0, 0.0, 90.0, 180.0, np.nan, -80.0,
                         33.0, 213.0, 123.0])
    separate = np.stack([images_module.load_resized(p, 48, h) for p, h in zip(paths, headings)])
    opened, turned = [], []
    real_open, real_turn = Image.open, images_module.north_up
    monkeypatch.setattr(Image, "open", lambda *a, **k: opened.append(a[0]) or real_open(*a, **k))
    monkeypatch.setattr(images_module, "north_up",
                        lambda *a, **k: turned.append(a[1]) or real_turn(*a, **k))
    together = images_module.load_resized_rows(paths, 48, headings)
    assert len(opened) == 4  # even, odd, even again (no longer straight after), the photo
    assert turned == [10.0, 55.0, 0.0, -80.0, 33.0]  # one resampling a family
    assert together.shape == separate.shape and together.dtype == np.uint8
    difference = np.abs(together.astype(np.float32) - separate.astype(np.float32))
    assert difference.mean(axis=(1, 2, 3)).max() < 1.5  # grey levels, of 255
    exact = [0, 2, 4, 5, 7, 8, 9, 10, 11]  # a family's first, and its half turns
    assert np.array_equal(together[exact], separate[exact])
    # a wrong way round would be far off: the texture is not symmetric
    wrong = np.rot90(together[0], 1, axes=(0, 1)).astype(np.float32)
    assert np.abs(wrong - separate[1]).mean() > 10
