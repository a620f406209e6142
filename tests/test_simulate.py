"""`geotiles simulate` on tiny orthophotos generated here (fixed seeds, valid georeferencing)."""

import math
from pathlib import Path

import numpy as np
import pytest
import rasterio
from click.testing import CliRunner
from PIL import Image
from pyproj import CRS, Geod, Transformer
from rasterio.enums import ColorInterp
from rasterio.transform import from_origin
from shapely.geometry import box

from benchmarks.regions import SHARED_DATA
from geotiles.appearance import (
    Appearance,
    AppearanceRanges,
    apply_appearance,
    draw_appearance,
)
from geotiles.cli import main
from geotiles.errors import InputError
from geotiles.image_effects import AIRLIGHT_RGB, encode_jpeg
from geotiles.index import make_locations, make_tiles, read_index, write_index
from geotiles.outputs import OutputExists
from geotiles.simulate import (
    SimulateConfig,
    local_frame,
    local_ground_to_pixel,
    simulate,
)

GEOD = Geod(ellps="WGS84")
UTM = "EPSG:32633"
X0, Y0 = 500_000.0, 5_000_000.0  # top-left corner of the UTM orthophotos
NEUTRAL = AppearanceRanges(
    exposure_stops=(0, 0), contrast=(1, 1), temperature=(0, 0), haze=(0, 0),
    blur_sigma_px=(0, 0), jpeg_quality=(95, 95),
)
SMALL = dict(altitudes_m=(20.0, 25.0), width_px=128, height_px=96, hfov_deg=60.0)


def write_ortho(path, bands, crs, transform, nodata=None, alpha=False):
    with rasterio.open(
        path, "w", driver="GTiff", width=bands.shape[2], height=bands.shape[1],
        count=bands.shape[0], dtype="uint8", crs=crs, transform=transform, nodata=nodata,
    ) as dataset:
        dataset.write(bands)
        if alpha:
            dataset.colorinterp = [ColorInterp.red, ColorInterp.green, ColorInterp.blue, ColorInterp.alpha]
    return path


def texture(rows, cols, seed=0):
    """8-pixel blocks of random colour, never darker than 60: black in a view means padding."""
    rng = np.random.default_rng(seed)
    blocks = rng.integers(60, 256, size=(3, rows // 8, cols // 8), dtype=np.uint8)
    return np.kron(blocks, np.ones((1, 8, 8), dtype=np.uint8))


def utm_ortho(path, size_m=100.0, pixel_m=0.1, **kwargs):
    n = round(size_m / pixel_m)
    return write_ortho(path, texture(n, n), UTM, from_origin(X0, Y0, pixel_m, pixel_m), **kwargs)


def utm_lonlat(x, y):
    return Transformer.from_crs(UTM, "EPSG:4326", always_xy=True).transform(x, y)


def make_dataset(directory, points, satellite=False, crs=UTM, ids=None):
    """Locations (named L0, L1, ... unless ``ids``) at (x, y) in ``crs``; optionally with one
    satellite tile row that simulate must keep."""
    directory = Path(directory)
    directory.mkdir()
    lon, lat = Transformer.from_crs(crs, "EPSG:4326", always_xy=True).transform(*zip(*points))
    ids = ids or [f"L{i}" for i in range(len(points))]
    if satellite:
        tiles = make_tiles(
            [{"tile_id": "satellite/2020/s0/L0", "location_id": "L0", "platform": "satellite",
              "scale": 0, "epoch": "2020", "location": "satellite/2020/s0/L0.jpg"}],
            [box(lon[0] - 1e-4, lat[0] - 1e-4, lon[0] + 1e-4, lat[0] + 1e-4)],
        )
    else:
        tiles = make_tiles([], [])
    write_index(directory, make_locations(ids, list(lon), list(lat)), tiles, {})
    return directory


def images_of(directory):
    return {p.relative_to(directory).as_posix(): p.read_bytes() for p in sorted(Path(directory).rglob("*.jpg"))}


def read_rgb(path):
    return np.asarray(Image.open(path).convert("RGB"), dtype=float)


def dark_line_centres(profile):
    """Centroids (in pixel-centre coordinates, pixel i at i + 0.5) of the dark lines of a 1-D
    brightness profile, leaving out lines cut by either end."""
    darkness = profile.max() - profile
    dark = darkness > darkness.max() / 2
    edges = np.flatnonzero(np.diff(dark.astype(int))) + 1
    starts, ends = edges[:-1], edges[1:]
    lines = [(s, e) for s, e in zip(starts, ends) if dark[s]]
    centres = np.array([np.average(np.arange(s, e) + 0.5, weights=darkness[s:e]) for s, e in lines])
    assert len(centres) >= 5, "too few ruler lines in view"
    return centres


def dark_line_spacing(profile):
    centres = dark_line_centres(profile)
    return np.polyfit(np.arange(len(centres)), centres, 1)[0]


def ruler(rows, cols, period_px, width_px):
    """White with black north-south lines every ``period_px`` columns."""
    bands = np.full((3, rows, cols), 255, dtype=np.uint8)
    for start in range(0, cols, period_px):
        bands[:, :, start:start + width_px] = 0
    return bands


@pytest.mark.parametrize("size", [(512, 384), (128, 96)])  # orthophoto decimated 1x and 3x
def test_footprint_on_the_rendered_image_matches_altitude_and_fov(tmp_path, size):
    # 0.05 m pixels, a 0.4 m line every 2 m starting at X0: the ground truth is the ruler itself.
    write_ortho(tmp_path / "ruler.tif", ruler(1000, 1000, 40, 8), UTM, from_origin(X0, Y0, 0.05, 0.05))
    altitude, hfov, (width_px, height_px) = 20.0, 60.0, size
    width_m = 2 * altitude * math.tan(math.radians(hfov) / 2)
    for heading in (0.0, 90.0):
        out = make_dataset(tmp_path / f"h{heading:g}", [(X0 + 25.0, Y0 - 25.0)])
        config = SimulateConfig(altitudes_m=(altitude,), width_px=width_px, height_px=height_px,
                                hfov_deg=hfov, heading_deg=heading, max_tilt_deg=0.0,
                                appearance=NEUTRAL)
        simulate(tmp_path / "ruler.tif", out, config)
        image = read_rgb(out / "uav/ruler/h20/L0_0.jpg")
        if heading == 0.0:  # lines run up the image: measure across its width
            profile, pixels, expected_m = image.mean(axis=(0, 2)), width_px, width_m
        else:  # image top is east: lines run across, measure down its height
            profile, pixels, expected_m = image.mean(axis=(1, 2)), height_px, width_m * height_px / width_px
        assert pixels * 2.0 / dark_line_spacing(profile) == pytest.approx(expected_m, rel=0.02)
        # Each line sits where the ruler put it (centre 0.2 m past a multiple of 2 m east of X0):
        # checks the pixel-centre conventions of the whole chain, not only the scale.
        metres_per_px = width_m / width_px
        offset = (dark_line_centres(profile) - pixels / 2) * metres_per_px
        east_of_x0 = 25.0 + (offset if heading == 0.0 else -offset)
        phase = (east_of_x0 - 0.2 + 1.0) % 2.0 - 1.0
        # Single centroids scatter by ~0.2 px (threshold quantisation); a convention error would
        # shift them all alike, by half a pixel or more.
        assert abs(phase.mean()) < 0.1 * metres_per_px and np.abs(phase).max() < 0.4 * metres_per_px


def test_footprint_in_web_mercator_is_in_ground_metres(tmp_path):
    # At 60 deg N one EPSG:3857 unit is about half a ground metre: lines every 4 units.
    lon0, lat0 = 10.0, 60.0
    x0, y0 = Transformer.from_crs("EPSG:4326", "EPSG:3857", always_xy=True).transform(lon0, lat0)
    write_ortho(tmp_path / "merc.tif", ruler(1000, 1000, 40, 8), "EPSG:3857",
                from_origin(x0 - 50.0, y0 + 50.0, 0.1, 0.1))
    out = make_dataset(tmp_path / "ds", [(x0, y0)], crs="EPSG:3857")
    altitude, hfov = 20.0, 60.0
    config = SimulateConfig(altitudes_m=(altitude,), hfov_deg=hfov, heading_deg=0.0,
                            max_tilt_deg=0.0, appearance=NEUTRAL)
    simulate(tmp_path / "merc.tif", out, config)
    to_lonlat = Transformer.from_crs("EPSG:3857", "EPSG:4326", always_xy=True)
    (la, lb), (pa, pb) = to_lonlat.transform([x0, x0 + 4.0], [y0, y0])
    line_spacing_m = GEOD.inv(la, pa, lb, pb)[2]
    metres_per_px = 2 * altitude * math.tan(math.radians(hfov) / 2) / 512
    image = read_rgb(out / "uav/merc/h20/L0_0.jpg")
    assert dark_line_spacing(image.mean(axis=(0, 2))) == pytest.approx(
        line_spacing_m / metres_per_px, rel=0.02
    )


def test_rows_describe_each_view(tmp_path):
    utm_ortho(tmp_path / "ortho.tif")
    centres = [(X0 + 50.0, Y0 - 50.0), (X0 + 60.0, Y0 - 40.0)]
    out = make_dataset(tmp_path / "ds", centres, satellite=True)
    config = SimulateConfig(**SMALL, views_per_altitude=2, max_tilt_deg=0.0, jitter_m=4.0)
    report = simulate(tmp_path / "ortho.tif", out, config, epoch="2021-05-01")
    assert (report.views_written, report.views_skipped, report.locations_uncovered) == (8, 0, 0)
    index = read_index(out)
    uav = index.uav()
    assert len(uav) == 8 and len(index.satellite()) == 1
    assert set(uav["epoch"]) == {"2021-05-01"} and uav["scale"].isna().all()
    assert sorted(set(uav["altitude_m"])) == [20.0, 25.0]
    assert uav["heading_deg"].between(0, 360).all() and uav["heading_deg"].nunique() == 8
    locations = index.locations.set_index("location_id")
    to_utm = Transformer.from_crs("EPSG:4326", UTM, always_xy=True)
    shifts = []
    for row in uav.itertuples():
        assert (out / row.location).is_file()
        centre = locations.loc[row.location_id]
        shift = GEOD.inv(centre.lon, centre.lat, row.lon, row.lat)[2]
        assert shift <= 4.0 + 1e-6
        shifts.append(shift)
        # A nadir view: the footprint is centred under the camera, w x h metres, gsd = w / 128.
        width = 2 * row.altitude_m * math.tan(math.radians(60.0) / 2)
        area, _ = GEOD.geometry_area_perimeter(row.geometry)
        assert abs(area) == pytest.approx(width * width * 96 / 128, rel=0.005)
        corner_x, corner_y = to_utm.transform(*np.asarray(row.geometry.exterior.coords)[:4].T)
        camera_x, camera_y = to_utm.transform(row.lon, row.lat)
        assert np.hypot(corner_x.mean() - camera_x, corner_y.mean() - camera_y) < 0.01
        assert row.gsd_m == pytest.approx(width / 128, rel=1e-6)
    assert max(shifts) > 0.5  # jitter really moved the camera off the location centre


def test_same_seed_same_bytes_whatever_the_order_or_subset(tmp_path):
    utm_ortho(tmp_path / "ortho.tif")
    centres = [(X0 + 40.0, Y0 - 40.0), (X0 + 50.0, Y0 - 60.0), (X0 + 60.0, Y0 - 50.0)]
    config = SimulateConfig(**SMALL, views_per_altitude=2, jitter_m=3.0)
    runs = {}
    for name, points in (("a", centres), ("b", centres)):
        runs[name] = make_dataset(tmp_path / name, points)
        simulate(tmp_path / "ortho.tif", runs[name], config)
    first, second = images_of(runs["a"]), images_of(runs["b"])
    assert len(first) == 12 and first == second
    columns = ["tile_id", "heading_deg", "lon", "lat", "tilt_deg"]
    assert read_index(runs["a"]).uav()[columns].equals(read_index(runs["b"]).uav()[columns])
    # L2 and L1 alone, in reverse order: the same views, byte for byte.
    subset = make_dataset(tmp_path / "subset", [centres[2], centres[1]], ids=["L2", "L1"])
    simulate(tmp_path / "ortho.tif", subset, config)
    assert images_of(subset) == {k: v for k, v in first.items() if "/L0_" not in k}
    reseeded = make_dataset(tmp_path / "seed1", centres)
    simulate(tmp_path / "ortho.tif", reseeded, SimulateConfig(**SMALL, views_per_altitude=2, jitter_m=3.0, seed=1))
    assert images_of(reseeded).keys() == first.keys() and images_of(reseeded) != first


def test_workers_do_not_change_the_bytes(tmp_path):
    utm_ortho(tmp_path / "ortho.tif")
    centres = [(X0 + 40.0 + 5 * i, Y0 - 50.0) for i in range(4)]
    config = SimulateConfig(**SMALL, jitter_m=2.0)
    one = make_dataset(tmp_path / "one", centres)
    two = make_dataset(tmp_path / "two", centres)
    simulate(tmp_path / "ortho.tif", one, config, workers=1)
    simulate(tmp_path / "ortho.tif", two, config, workers=2)
    assert images_of(one) == images_of(two) and len(images_of(one)) == 8


@pytest.mark.parametrize("invalid_by", ["nodata tag", "alpha band"])
def test_nodata_and_edges_are_skipped_or_filled_never_black(tmp_path, invalid_by):
    bands = texture(1000, 1000)
    invalid = np.zeros((1000, 1000), dtype=bool)
    invalid[:, :400] = True  # west of X0 + 40 m
    if invalid_by == "nodata tag":
        bands[:, invalid] = 0
        write_ortho(tmp_path / "ortho.tif", bands, UTM, from_origin(X0, Y0, 0.1, 0.1), nodata=0)
    else:
        alpha = np.where(invalid, 0, 255).astype(np.uint8)[None]
        write_ortho(tmp_path / "ortho.tif", np.concatenate([bands, alpha]), UTM,
                    from_origin(X0, Y0, 0.1, 0.1), alpha=True)
    width = 2 * 20.0 * math.tan(math.radians(30.0))
    centres = [
        (X0 + 20.0, Y0 - 50.0),  # on nodata
        (X0 + 75.0, Y0 - 50.0),  # all valid
        (X0 + 40.0 + 0.4 * width, Y0 - 50.0),  # a tenth of the view over nodata
        (X0 + 98.0, Y0 - 50.0),  # half off the raster's east edge
    ]
    out = make_dataset(tmp_path / "ds", centres)
    config = SimulateConfig(altitudes_m=(20.0,), width_px=128, height_px=96, hfov_deg=60.0,
                            heading_deg=0.0, max_tilt_deg=0.0, max_invalid=0.2,
                            appearance=NEUTRAL)
    report = simulate(tmp_path / "ortho.tif", out, config)
    assert (report.views_written, report.locations_uncovered) == (2, 2)
    uav = read_index(out).uav().set_index("location_id")
    assert sorted(uav.index) == ["L1", "L2"]
    assert uav.loc["L1", "nodata_fraction"] == 0.0
    assert uav.loc["L2", "nodata_fraction"] == pytest.approx(0.1, abs=0.02)
    assert read_rgb(out / uav.loc["L2", "location"]).min() > 25  # filled, not black


def test_an_ortho_that_covers_nothing_is_an_error_and_leaves_no_trace(tmp_path):
    ortho = utm_ortho(tmp_path / "elsewhere.tif")
    out = make_dataset(tmp_path / "ds", [(X0 + 5000.0, Y0 - 5000.0)], satellite=True)
    with pytest.raises(InputError, match="covers none of the 1 locations") as caught:
        simulate(ortho, out, SimulateConfig(**SMALL))
    assert caught.value.path == str(ortho)
    assert sorted(p.name for p in out.iterdir()) == ["index.gpkg"]
    assert len(read_index(out).tiles) == 1
    result = CliRunner().invoke(main, ["simulate", str(ortho), "--out", str(out), "--size", "128x96"])
    assert result.exit_code == 1 and "elsewhere.tif" in result.output and "covers none" in result.output


def test_bad_orthos_are_named(tmp_path):
    out = make_dataset(tmp_path / "ds", [(X0, Y0)])
    (tmp_path / "text.tif").write_text("not a raster")
    with pytest.raises(InputError, match="text.tif"):
        simulate(tmp_path / "text.tif", out)
    with pytest.raises(InputError, match="missing.tif"):
        simulate(tmp_path / "missing.tif", out)
    with rasterio.open(tmp_path / "nocrs.tif", "w", driver="GTiff", width=8, height=8, count=3, dtype="uint8") as ds:
        ds.write(texture(8, 8))
    with pytest.raises(InputError, match="nocrs.tif"):
        simulate(tmp_path / "nocrs.tif", out)


def test_rerun_refuses_or_replaces_without_duplicates(tmp_path):
    utm_ortho(tmp_path / "ortho.tif")
    out = make_dataset(tmp_path / "ds", [(X0 + 50.0, Y0 - 50.0)], satellite=True)
    simulate(tmp_path / "ortho.tif", out, SimulateConfig(**SMALL))
    with pytest.raises(OutputExists, match="already holds views"):  # the CLI names --overwrite
        simulate(tmp_path / "ortho.tif", out, SimulateConfig(**SMALL))
    simulate(tmp_path / "ortho.tif", out, SimulateConfig(**{**SMALL, "altitudes_m": (30.0,)}), overwrite=True)
    index = read_index(out)
    assert list(index.uav()["altitude_m"]) == [30.0] and len(index.satellite()) == 1
    assert sorted(images_of(out)) == ["uav/ortho/h30/L0_0.jpg"]
    assert not any(p.name.startswith(".") for p in out.rglob("*"))


def test_cli_writes_views_and_rejects_bad_options(tmp_path):
    utm_ortho(tmp_path / "ortho.tif")
    out = make_dataset(tmp_path / "ds", [(X0 + 50.0, Y0 - 50.0)])
    args = ["simulate", str(tmp_path / "ortho.tif"), "--out", str(out), "--size", "128x96",
            "--hfov", "60", "--altitudes", "20,25", "--views-per-altitude", "2", "-q"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert "4 views written" in result.output and len(images_of(out)) == 4
    assert CliRunner().invoke(main, args[:4] + ["--size", "128by96"]).exit_code == 1
    assert CliRunner().invoke(main, args[:4] + ["--hfov", "170", "--max-tilt", "20"]).exit_code == 1


def test_local_affine_matches_the_exact_transform():
    rng = np.random.default_rng(5)
    # Pixels are about 0.1 m in all three (1e-6 deg is ~0.1 m); tolerances in pixels.
    cases = (("EPSG:3857", 10.0, 60.0, 0.05), (UTM, 16.5, 45.0, 0.001), ("EPSG:4326", 85.5, 27.6, 0.01))
    for crs, lon, lat, tolerance in cases:
        transform = from_origin(0.0, 0.0, 1e-6, 1e-6) if crs == "EPSG:4326" else from_origin(0.0, 0.0, 0.1, 0.1)
        matrix, error = local_ground_to_pixel(local_frame(lon, lat), CRS.from_user_input(crs), transform, 100.0)
        # Independent truth: pyproj's own transform from an equivalent local CRS.
        local = CRS.from_proj4(f"+proj=aeqd +lat_0={lat} +lon_0={lon} +datum=WGS84 +units=m")
        exact = Transformer.from_crs(local, crs, always_xy=True)
        points = rng.uniform(-100, 100, size=(20, 2))
        x, y = exact.transform(points[:, 0], points[:, 1])
        col, row = ~transform @ (x, y)
        fitted = points @ matrix[:2, :2].T + matrix[:2, 2]
        assert np.abs(fitted - np.column_stack([col, row])).max() < tolerance
        assert error < tolerance


def test_appearance_effects_by_hand():
    grey = np.full((4, 4, 3), 0.25, dtype=np.float32)
    np.testing.assert_allclose(apply_appearance(grey, Appearance(exposure_stops=1.0)), 0.5, rtol=1e-6)
    warm = apply_appearance(grey, Appearance(temperature=0.1))
    np.testing.assert_allclose(warm[0, 0], [0.275, 0.25, 0.225], rtol=1e-6)
    halves = np.concatenate([np.full((2, 4, 3), 0.4), np.full((2, 4, 3), 0.6)]).astype(np.float32)
    stretched = apply_appearance(halves, Appearance(contrast=2.0))
    np.testing.assert_allclose(stretched[[0, 3], 0, 0], [0.3, 0.7], rtol=1e-6)
    black = np.zeros((2, 2, 3), dtype=np.float32)
    np.testing.assert_allclose(apply_appearance(black, Appearance(haze=0.5))[0, 0], AIRLIGHT_RGB * 0.5, rtol=1e-6)
    noise = np.random.default_rng(0).random((32, 32, 3)).astype(np.float32)
    blurred = apply_appearance(noise, Appearance(blur_sigma_px=1.0))
    assert blurred.mean() == pytest.approx(noise.mean(), abs=0.01) and blurred.std() < noise.std() / 2


def test_appearance_draws_stay_in_range_and_repeat_with_the_seed():
    ranges = AppearanceRanges()
    draws = [draw_appearance(np.random.default_rng(s), ranges) for s in range(200)]
    for name in ("exposure_stops", "contrast", "temperature", "haze", "blur_sigma_px", "jpeg_quality"):
        low, high = getattr(ranges, name)
        values = [getattr(d, name) for d in draws]
        assert low <= min(values) and max(values) <= high and len(set(values)) > 1
    assert draw_appearance(np.random.default_rng(7), ranges) == draw_appearance(np.random.default_rng(7), ranges)
    image = np.random.default_rng(1).random((16, 16, 3))
    assert encode_jpeg(image, 80) == encode_jpeg(image.copy(), 80)
    with pytest.raises(ValueError):
        AppearanceRanges(haze=(0.0, 1.5))


BRIGHTON = SHARED_DATA / "brighton_uav" / "brighton_pointcloud_rgb_0p1m.tif"


@pytest.mark.shared_data
@pytest.mark.skipif(not BRIGHTON.is_file(), reason="../shared/data (Brighton orthophoto) is absent")
def test_real_orthophoto_views_stay_on_its_valid_pixels(tmp_path):
    """The Brighton orthophoto's alpha band leaves 60 % of it empty: every written view's
    footprint, cut out of that mask independently, must hold at most the allowed invalid share."""
    import shapely
    from rasterio.features import geometry_mask

    with rasterio.open(BRIGHTON) as dataset:
        valid = dataset.dataset_mask() > 0
        crs, transform, bounds = dataset.crs, dataset.transform, dataset.bounds
    xs = np.linspace(bounds.left + 12, bounds.right - 12, 8)
    ys = np.linspace(bounds.bottom + 12, bounds.top - 12, 8)
    out = make_dataset(tmp_path / "ds", [(x, y) for x in xs for y in ys], crs=crs)
    config = SimulateConfig(altitudes_m=(15.0,), width_px=128, height_px=96, max_invalid=0.05)
    report = simulate(BRIGHTON, out, config)
    assert report.views_written >= 5 and report.locations_uncovered >= 5
    to_raster_crs = Transformer.from_crs("EPSG:4326", crs, always_xy=True).transform
    for row in read_index(out).uav().itertuples():
        footprint = shapely.transform(row.geometry, to_raster_crs, interleaved=False)
        inside = ~geometry_mask([footprint], valid.shape, transform)
        assert 1.0 - valid[inside].mean() <= 0.05 + 0.02  # allowed share, plus pixel rounding
