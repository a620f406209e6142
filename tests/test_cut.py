"""geotiles cut on tiny generated rasters: geometry against pyproj, epochs, nodata, types, reruns."""

from __future__ import annotations

import hashlib
import json
import math

import numpy as np
import pytest
import rasterio
import shapely
from PIL import Image
from pyproj import Geod, Transformer
from rasterio.enums import ColorInterp
from rasterio.transform import from_origin
from shapely.geometry import box

from geotiles.cut import CutOptions, cut
from geotiles.errors import InputError
from geotiles.index import read_index
from tests.rasters import position_raster, write_raster

GEOD = Geod(ellps="WGS84")
TILE = CutOptions(scales=2, spacing_m=20, size_m=40, scale_ratio=1.5, tile_px=33, image_format="png")


def _pixel_lonlat(footprint, i, j, n):
    """lon/lat of the centre of tile pixel (row i, col j) from the footprint's 4 corners."""
    (lon_nw, lat_nw), (lon_ne, lat_ne), (lon_se, lat_se), (lon_sw, lat_sw) = list(footprint.exterior.coords)[:4]
    u, v = (j + 0.5) / n, (i + 0.5) / n
    lon = (1 - u) * (1 - v) * lon_nw + u * (1 - v) * lon_ne + u * v * lon_se + (1 - u) * v * lon_sw
    lat = (1 - u) * (1 - v) * lat_nw + u * (1 - v) * lat_ne + u * v * lat_se + (1 - u) * v * lat_sw
    return lon, lat


def _check_positions(index, raster_path, tolerance_px=0.75):
    """Tile pixels hold the raster pixels that pyproj says lie under them."""
    with rasterio.open(raster_path) as src:
        to_raster = Transformer.from_crs("EPSG:4326", src.crs, always_xy=True)
        inverse = ~src.transform
        for row in index.tiles.itertuples():
            pixels = np.asarray(Image.open(index.image_path(row.location)))
            n = pixels.shape[0]
            for i, j in [(n // 2, n // 2), (n // 4, n // 4), (3 * n // 4, n // 3)]:
                lon, lat = (row.lon, row.lat) if (i, j) == (n // 2, n // 2) else _pixel_lonlat(row.geometry, i, j, n)
                x, y = to_raster.transform(lon, lat)
                col, r = inverse @ (x, y)
                expect = np.array([col - 0.5, r - 0.5]) % 256
                if np.any(np.minimum(expect, 256 - expect) < 8):
                    continue  # decimation averages across the mod-256 wrap of the encoding
                got = pixels[i, j, :2].astype(float)
                diff = np.abs((got - expect + 128) % 256 - 128)
                assert diff.max() <= tolerance_px, (row.tile_id, i, j, got, expect)


@pytest.mark.parametrize(
    "crs, lat, units",
    [
        ("EPSG:32633", 47.0, lambda lat: 1.0),
        ("EPSG:3857", 60.0, lambda lat: 1 / math.cos(math.radians(lat))),
        ("EPSG:4326", 27.6, lambda lat: 1 / 111_000.0),
    ],
    ids=["utm", "web-mercator", "geographic"],
)
def test_tiles_are_ground_squares_at_the_reported_centres(tmp_path, crs, lat, units):
    lon = 15.0
    raster = position_raster(tmp_path / "r.tif", crs, lon, lat, extent_m=130, res_m=1.0, ground_units=units(lat))
    index = read_index(cut([raster], tmp_path / "out", TILE).parent)

    # The grid: neighbouring locations are `spacing` ground metres apart (geodesic on WGS84).
    loc = index.locations.set_index("location_id")
    row0 = sorted(i for i in loc.index if i.startswith("r0000"))
    _, _, east = GEOD.inv(loc.lon[row0[0]], loc.lat[row0[0]], loc.lon[row0[1]], loc.lat[row0[1]])
    assert east == pytest.approx(20.0, rel=1e-4)

    # Each footprint is a square of the scale's size on the ground.
    for row in index.tiles.itertuples():
        side = TILE.footprint_m(row.scale)
        corners = list(row.geometry.exterior.coords)[:4]
        for a, b in zip(corners, corners[1:] + corners[:1]):
            _, _, length = GEOD.inv(*a, *b)
            assert length == pytest.approx(side, rel=1e-3)
        assert row.gsd_m == pytest.approx(side / TILE.tile_px)

    # Content: every checked tile pixel is the raster pixel under it (positions encoded in R, G).
    _check_positions(index, raster)


def test_decimated_reads_keep_the_geometry(tmp_path):
    """A raster 5x finer than the tiles is read decimated; positions stay within 1/3 tile pixel.

    GDAL rounds its decimated averages to the sample type (half a unit) and the final rounding
    adds another half, so the position-encoding values carry up to ~1 unit of quantisation; the
    tolerance of 1.5 source pixels (0.375 m) is a third of a 1.21 m tile pixel.
    """
    raster = position_raster(tmp_path / "r.tif", "EPSG:32633", 15.0, 47.0, extent_m=130, res_m=0.25)
    index = read_index(cut([raster], tmp_path / "out", TILE).parent)
    _check_positions(index, raster, tolerance_px=1.5)


def test_centres_match_an_independent_pyproj_transform(tmp_path):
    raster = position_raster(tmp_path / "r.tif", "EPSG:32633", 15.0, 47.0, extent_m=130, res_m=1.0)
    index = read_index(cut([raster], tmp_path / "out", TILE).parent)
    grid = index.meta["grid"]
    to_wgs84 = Transformer.from_crs(index.meta["ground_crs"], "EPSG:4326", always_xy=True)
    for row in index.locations.itertuples():
        r, c = int(row.location_id[1:5]), int(row.location_id[6:10])
        lon, lat = to_wgs84.transform(grid["origin_x"] + c * grid["spacing"], grid["origin_y"] - r * grid["spacing"])
        assert abs(lon - row.lon) < 1e-7 and abs(lat - row.lat) < 1e-7
        assert row.geometry.x == pytest.approx(row.lon, abs=1e-9)


def test_epochs_share_locations_and_align_by_georeferencing(tmp_path):
    first = position_raster(tmp_path / "site_20190601.tif", "EPSG:32633", 15.0, 47.0, 130, 1.0)
    # The second epoch: another CRS and a pixel grid shifted by 2.3 m, as NAIP years are.
    with rasterio.open(first) as src:
        data, transform = src.read(), src.transform
    shifted = write_raster(
        tmp_path / "site_20210715.tif", data, "EPSG:32633",
        from_origin(transform.c + 2.3, transform.f - 1.1, 1.0, 1.0),
    )
    index = read_index(cut([first, shifted], tmp_path / "out", TILE).parent)
    assert set(index.tiles.epoch) == {"2019-06-01", "2021-07-15"}
    by_epoch = index.tiles.groupby("epoch")
    per_epoch = {e: set(t.location_id) for e, t in by_epoch}
    assert per_epoch["2019-06-01"] & per_epoch["2021-07-15"]
    for epoch, raster in [("2019-06-01", first), ("2021-07-15", shifted)]:
        one = read_index(tmp_path / "out")
        one.tiles = one.tiles[one.tiles.epoch == epoch]
        _check_positions(one, raster)


def test_nodata_tiles_are_skipped_and_partial_ones_recorded(tmp_path):
    raster = position_raster(tmp_path / "r.tif", "EPSG:32633", 15.0, 47.0, 130, 1.0)
    with rasterio.open(raster) as src:
        data, transform, crs = src.read(), src.transform, src.crs
    data[:, :, :50] = 7  # the western 50 m carry the nodata value
    tagged = write_raster(tmp_path / "tagged.tif", data, crs, transform, nodata=7)
    strict = read_index(cut([tagged], tmp_path / "strict", TILE).parent)
    west_edge = transform.c + 50
    to_utm = Transformer.from_crs("EPSG:4326", crs, always_xy=True)
    for row in strict.tiles.itertuples():
        x, _ = to_utm.transform(row.lon, row.lat)
        assert x - TILE.footprint_m(row.scale) / 2 >= west_edge - 0.5 * 0.02 * TILE.footprint_m(row.scale)
        assert row.nodata_fraction <= TILE.max_invalid
    loose = read_index(cut([tagged], tmp_path / "loose", CutOptions(**{**TILE.__dict__, "max_invalid": 0.5})).parent)
    partial = loose.tiles[loose.tiles.nodata_fraction > 0.05]
    assert len(partial) > 0 and len(loose.tiles) > len(strict.tiles)
    with rasterio.open(tagged) as src:
        valid = box(west_edge, src.bounds.bottom, src.bounds.right, src.bounds.top)
    for row in partial.itertuples():
        footprint = shapely.transform(row.geometry, to_utm.transform, interleaved=False)
        expected = 1 - footprint.intersection(valid).area / footprint.area
        assert row.nodata_fraction == pytest.approx(expected, abs=0.03)
        pixels = np.asarray(Image.open(loose.image_path(row.location)))
        # Invalid pixels are blanked to black, never left holding the nodata value.
        assert not (pixels == 7).all(axis=2).any()
        assert (pixels == 0).all(axis=2).mean() == pytest.approx(row.nodata_fraction, abs=0.05)

    # The same file without its tag, with --nodata given, gives the same tiles.
    untagged = write_raster(tmp_path / "untagged.tif", data, crs, transform)
    override = read_index(cut([untagged], tmp_path / "override", CutOptions(**{**TILE.__dict__, "nodata": 7})).parent)
    assert list(override.tiles.location_id) == list(strict.tiles.location_id)


def test_alpha_band_is_a_mask(tmp_path):
    raster = position_raster(tmp_path / "r.tif", "EPSG:32633", 15.0, 47.0, 130, 1.0)
    with rasterio.open(raster) as src:
        data, transform, crs = src.read(), src.transform, src.crs
    alpha = np.full(data.shape[1:], 255, np.uint8)
    alpha[:50, :] = 0  # the northern 50 m are empty
    rgba = write_raster(
        tmp_path / "rgba.tif", np.concatenate([data, alpha[None]]), crs, transform,
        colorinterp=[ColorInterp.red, ColorInterp.green, ColorInterp.blue, ColorInterp.alpha],
    )
    index = read_index(cut([rgba], tmp_path / "out", TILE).parent)
    north_edge = transform.f - 50
    to_utm = Transformer.from_crs("EPSG:4326", crs, always_xy=True)
    assert len(index.tiles) > 0
    for row in index.tiles.itertuples():
        _, y = to_utm.transform(row.lon, row.lat)
        assert y + TILE.footprint_m(row.scale) / 2 <= north_edge + 0.02 * TILE.footprint_m(row.scale)
    _check_positions(index, rgba)


def test_uint16_holding_8_bit_values_is_taken_as_is(tmp_path):
    raster = position_raster(tmp_path / "r.tif", "EPSG:32633", 15.0, 47.0, 130, 1.0)
    with rasterio.open(raster) as src:
        data, transform, crs = src.read(), src.transform, src.crs
    wide = write_raster(tmp_path / "wide.tif", data.astype(np.uint16), crs, transform)
    index = read_index(cut([wide], tmp_path / "out", TILE).parent)
    _check_positions(index, raster)


def test_uint16_wide_range_is_stretched_by_percentiles(tmp_path):
    rng = np.random.default_rng(1)
    data = rng.integers(1000, 3000, (3, 260, 260)).astype(np.uint16)
    raster = write_raster(tmp_path / "r.tif", data, "EPSG:32633", from_origin(500000, 5200000, 0.5, 0.5))
    index = read_index(cut([raster], tmp_path / "out", TILE).parent)
    low, high = index.meta["inputs"][0]["scaling"]
    assert low == pytest.approx(np.percentile(data, 0.1), abs=30)
    assert high == pytest.approx(np.percentile(data, 99.9), abs=30)
    pixels = np.asarray(Image.open(index.image_path(index.tiles.location.iloc[0])))
    assert 90 < pixels.mean() < 165  # the middle of 1000..3000 maps near the middle of 0..255


def test_float_rasters_are_refused(tmp_path):
    data = np.zeros((3, 200, 200), np.float32)
    raster = write_raster(tmp_path / "f.tif", data, "EPSG:32633", from_origin(500000, 5200000, 0.5, 0.5))
    with pytest.raises(InputError, match="unsupported sample type float32"):
        cut([raster], tmp_path / "out", TILE)
    assert not (tmp_path / "out").exists()


def _tree_digest(directory):
    """The dataset's bytes, less what records this copy on this disk rather than its content:
    the GeoPackage's time stamps, and the list of files (their times) with its entry in the
    manifest (a digest under this user's key)."""
    from geotiles.ownership import LISTING, MANIFEST

    digest = hashlib.sha256()
    for path in sorted(directory.rglob("*")):
        if path.is_file() and path.suffix != ".gpkg" and path.name != LISTING:
            digest.update(str(path.relative_to(directory)).encode())
            if path.name == MANIFEST:
                manifest = json.loads(path.read_text())
                manifest.pop("files", None)
                digest.update(json.dumps(manifest, sort_keys=True).encode())
            else:
                digest.update(path.read_bytes())
    return digest.hexdigest()


def test_rerun_with_overwrite_is_identical(tmp_path):
    raster = position_raster(tmp_path / "r.tif", "EPSG:32633", 15.0, 47.0, 130, 1.0)
    options = CutOptions(**{**TILE.__dict__, "image_format": "jpg"})
    cut([raster], tmp_path / "out", options)
    first = _tree_digest(tmp_path / "out"), read_index(tmp_path / "out")
    cut([raster], tmp_path / "out", options, overwrite=True)
    second = _tree_digest(tmp_path / "out"), read_index(tmp_path / "out")
    assert first[0] == second[0]
    assert first[1].tiles.drop(columns="geometry").equals(second[1].tiles.drop(columns="geometry"))
    assert first[1].meta == second[1].meta


def test_existing_output_is_refused_without_overwrite(tmp_path):
    raster = position_raster(tmp_path / "r.tif", "EPSG:32633", 15.0, 47.0, 130, 1.0)
    cut([raster], tmp_path / "out", TILE)
    before = _tree_digest(tmp_path / "out")
    with pytest.raises(InputError, match="already exists"):
        cut([raster], tmp_path / "out", TILE)
    assert _tree_digest(tmp_path / "out") == before


def test_interrupted_run_leaves_nothing_that_looks_finished(tmp_path, monkeypatch):
    import geotiles.cut as cut_module

    raster = position_raster(tmp_path / "r.tif", "EPSG:32633", 15.0, 47.0, 130, 1.0)
    original = cut_module.cut_chunk

    def interrupted(*args):
        original(*args)
        raise KeyboardInterrupt

    monkeypatch.setattr(cut_module.run, "cut_chunk", interrupted)
    with pytest.raises(KeyboardInterrupt):
        cut([raster], tmp_path / "out", TILE)
    assert not (tmp_path / "out").exists()
    assert not (tmp_path / ".out.partial").exists()

    # A staging directory left by a run that was killed outright is cleared by the next run.
    monkeypatch.setattr(cut_module.run, "cut_chunk", original)
    stale = tmp_path / ".out.partial" / "satellite" / "stale.png"
    stale.parent.mkdir(parents=True)
    stale.write_bytes(b"half")
    index = read_index(cut([raster], tmp_path / "out", TILE).parent)
    assert not (tmp_path / "out" / "satellite" / "stale.png").exists()
    assert all(index.image_path(p).is_file() for p in index.tiles.location)


@pytest.mark.slow
def test_two_workers_give_the_same_dataset(tmp_path, monkeypatch):
    import geotiles.cut as cut_module

    monkeypatch.setattr(cut_module.plan, "CHUNK_BUFFER_PX", 100)  # several chunks on a tiny raster
    raster = position_raster(tmp_path / "r.tif", "EPSG:32633", 15.0, 47.0, 200, 1.0)
    cut([raster], tmp_path / "one", TILE)
    cut([raster], tmp_path / "two", TILE, workers=2)
    assert len(cut_module.Plan.chunks(cut_module.plan_cut([raster], TILE))) > 1
    assert _tree_digest(tmp_path / "one") == _tree_digest(tmp_path / "two")
    one, two = read_index(tmp_path / "one"), read_index(tmp_path / "two")
    assert one.tiles.drop(columns="geometry").equals(two.tiles.drop(columns="geometry"))


def test_gdal_fallback_agrees_with_the_affine_path(tmp_path, monkeypatch):
    """Tiles whose CRS map is not affine enough go through GDAL's warper; both paths agree."""
    import geotiles.cut as cut_module

    raster = position_raster(tmp_path / "r.tif", "EPSG:3857", 15.0, 60.0, 130, 1.0, ground_units=2.0)
    affine = read_index(cut([raster], tmp_path / "affine", TILE).parent)
    monkeypatch.setattr(cut_module.warp, "AFFINE_TOLERANCE_PX", -1.0)
    gdal = read_index(cut([raster], tmp_path / "gdal", TILE).parent)
    _check_positions(gdal, raster)
    assert list(affine.tiles.tile_id) == list(gdal.tiles.tile_id)
    for a, b in zip(affine.tiles.location, gdal.tiles.location):
        pa = np.asarray(Image.open(affine.image_path(a)), np.int16)
        pb = np.asarray(Image.open(gdal.image_path(b)), np.int16)
        assert np.median(np.abs(pa[..., :2] - pb[..., :2])) <= 1


def test_valid_extent_of_a_raster_without_masks_is_its_bounds(tmp_path):
    """No nodata, alpha or mask: the extent is taken from the header (no probe decoding the
    file), and agrees with the probe's answer for the same pixels under a nodata tag they never
    hold, and with rasterio's bounds."""
    from geotiles.raster import open_source, valid_pixel_bounds

    raster = position_raster(tmp_path / "r.tif", "EPSG:32633", 15.0, 47.0, 130, 1.0)
    with rasterio.open(raster) as src:
        data, transform, crs, bounds = src.read(), src.transform, src.crs, src.bounds
    tagged = write_raster(tmp_path / "tagged.tif", np.maximum(data, 1), crs, transform, nodata=0)
    header = valid_pixel_bounds(open_source(raster))
    probed = valid_pixel_bounds(open_source(tagged))
    assert header == pytest.approx(tuple(bounds), abs=1e-6)
    assert probed == pytest.approx(header, abs=1e-6)


def test_fine_rasters_get_smaller_chunks(tmp_path, monkeypatch):
    """A chunk's full-resolution window stays within CHUNK_SOURCE_PX pixels a side."""
    import geotiles.cut as cut_module

    monkeypatch.setattr(cut_module.plan, "CHUNK_SOURCE_PX", 400)
    raster = position_raster(tmp_path / "r.tif", "EPSG:32633", 15.0, 47.0, 200, 0.25)
    plan = cut_module.plan_cut([raster], TILE)
    largest = TILE.footprint_m(TILE.scales - 1)
    for flat in plan.chunks():
        xs, ys = plan.grid.xy(flat)
        span_m = max(np.ptp(xs), np.ptp(ys)) + largest
        assert span_m <= 400 * plan.sources[0].ground_res_m + 1e-6
    # 400 px of 0.25 m = 100 m: (100 - 60) // 20 + 1 = 3 locations a side, not the 9 x 9 grid.
    assert max(len(flat) for flat in plan.chunks()) == 9


def test_validity_shortcut_changes_no_byte(tmp_path, monkeypatch):
    """Tiles inside a fully valid buffer skip averaging their validity; averaging every tile
    gives the same files, including the partial tiles at the raster's edge."""
    import geotiles.cut as cut_module

    raster = position_raster(tmp_path / "r.tif", "EPSG:32633", 15.0, 47.0, 130, 1.0)
    options = CutOptions(**{**TILE.__dict__, "max_invalid": 0.3})  # keeps tiles that overhang the edge
    index = read_index(cut([raster], tmp_path / "fast", options).parent)
    assert (index.tiles.nodata_fraction > 0).any() and (index.tiles.nodata_fraction == 0).any()
    monkeypatch.setattr(cut_module.warp, "_surely_valid", lambda buffer, coeffs, n: np.zeros(len(coeffs), bool))
    cut([raster], tmp_path / "averaged", options)
    assert _tree_digest(tmp_path / "fast") == _tree_digest(tmp_path / "averaged")
    averaged = read_index(tmp_path / "averaged")
    assert index.tiles.drop(columns="geometry").equals(averaged.tiles.drop(columns="geometry"))


def test_stage_times_add_up_within_the_wall_time(tmp_path):
    import time

    from geotiles.timing import StageTimes

    raster = position_raster(tmp_path / "r.tif", "EPSG:32633", 15.0, 47.0, 130, 1.0)
    times = StageTimes()
    start = time.perf_counter()
    cut([raster], tmp_path / "out", TILE, times=times)
    wall = time.perf_counter() - start
    assert set(times.seconds) == {"plan", "read", "decimate", "resample", "encode", "write", "index"}
    assert all(seconds > 0 for seconds in times.seconds.values())
    assert sum(times.seconds.values()) <= wall


def test_world_files_open_each_tile_georeferenced(tmp_path):
    """GDAL reads a tile with its world file and .aux.xml; the pixel centre of the tile maps,
    through pyproj, to the tile's lon/lat in the index, and its corners to the footprint."""
    from pyproj import Transformer

    raster = position_raster(tmp_path / "r.tif", "EPSG:32633", 15.0, 47.0, 160, 0.5)
    options = CutOptions(scales=2, spacing_m=20, size_m=60, tile_px=48, world_files=True)
    cut([raster], tmp_path / "out", options)
    index = read_index(tmp_path / "out")
    for row in index.tiles.sample(6, random_state=0).itertuples():
        with rasterio.open(tmp_path / "out" / row.location) as tile:
            assert tile.crs is not None and tile.width == 48
            to_wgs84 = Transformer.from_crs(tile.crs, "EPSG:4326", always_xy=True)
            centre = to_wgs84.transform(*(tile.transform @ (24, 24)))
            corners = [to_wgs84.transform(*(tile.transform @ c)) for c in ((0, 0), (48, 0), (48, 48), (0, 48))]
        assert centre == pytest.approx((row.lon, row.lat), abs=1e-9)
        assert np.asarray(corners) == pytest.approx(np.asarray(row.geometry.exterior.coords)[:4], abs=1e-9)


def test_work_units_cover_every_location_once(tmp_path, monkeypatch):
    """Whole chunks, largest first, then the last `workers` chunks in bands of whole rows."""
    import geotiles.cut as cut_module

    monkeypatch.setattr(cut_module.plan, "CHUNK_BUFFER_PX", 100)
    raster = position_raster(tmp_path / "r.tif", "EPSG:32633", 15.0, 47.0, 200, 1.0)
    plan = cut_module.plan_cut([raster], TILE)
    chunks = plan.chunks()
    assert cut_module.work_units(plan, 1) and all(
        u.start == 0 and u.stop == len(chunks[u.chunk]) for u in cut_module.work_units(plan, 1))
    for workers in (2, 3):
        units = cut_module.work_units(plan, workers)
        covered = np.concatenate([u.flat[u.start:u.stop] for u in units])
        assert sorted(covered) == list(range(plan.grid.size))
        bands = units[-workers * workers:]
        split = {u.chunk for u in bands}
        assert len(split) == workers and all(u.stop - u.start < len(u.flat) for u in bands)
        assert all(u.stop - u.start == len(u.flat) for u in units[:-workers * workers])
        smallest_split = min(len(chunks[i]) for i in split)
        assert all(len(u.flat) >= smallest_split for u in units[:-workers * workers]
                   if len(u.flat) // len(np.unique(u.flat % plan.grid.cols)) >= workers)
        for u in units:  # whole rows of the chunk
            width = len(np.unique(u.flat % plan.grid.cols))
            assert u.start % width == 0 and u.stop % width == 0


@pytest.mark.parametrize("tolerance", [0.05, -1.0], ids=["affine", "gdal-warper"])
def test_bands_of_a_chunk_give_its_bytes(tmp_path, monkeypatch, tolerance):
    """Bands of rows of a chunk (a raster decimated by 2 and 3, tiles over its edge kept) give
    the whole chunk's tiles and rows, by the affine renderer and by GDAL's warper."""
    import geotiles.cut as cut_module

    monkeypatch.setattr(cut_module.warp, "AFFINE_TOLERANCE_PX", tolerance)
    raster = position_raster(tmp_path / "r.tif", "EPSG:32633", 15.0, 47.0, 160, 0.5)
    options = CutOptions(**{**TILE.__dict__, "max_invalid": 0.3, "image_format": "jpg"})
    plan = cut_module.plan_cut([raster], options)
    (flat,) = plan.chunks()
    width = len(np.unique(flat % plan.grid.cols))
    whole, _ = cut_module.cut_chunk(plan, flat, tmp_path / "whole")
    banded = []
    for start, stop in [(0, 2 * width), (2 * width, 3 * width), (3 * width, len(flat))]:
        banded += cut_module.cut_chunk(plan, flat, tmp_path / "bands", start, stop)[0]
    assert sorted(banded) == sorted(whole) and any(row[3] > 0 for row in whole)
    assert _tree_digest(tmp_path / "whole") == _tree_digest(tmp_path / "bands")


def test_kept_working_arrays_carry_nothing_from_chunk_to_chunk(tmp_path, monkeypatch):
    """The cutter's kept arrays (geotiles.buffers) are reused uninitialised: a cut whose every
    kept array comes full of noise gives the same bytes, for whole chunks and bands of one,
    over nodata edges, and two chunks in a row reuse the memory."""
    import geotiles.buffers as buffers
    import geotiles.cut as cut_module

    raster = position_raster(tmp_path / "r.tif", "EPSG:32633", 15.0, 47.0, 160, 0.5)
    options = CutOptions(**{**TILE.__dict__, "max_invalid": 0.3, "image_format": "jpg"})
    plan = cut_module.plan_cut([raster], options)
    (flat,) = plan.chunks()
    width = len(np.unique(flat % plan.grid.cols))
    parts = [(0, len(flat)), (0, 2 * width), (2 * width, len(flat))]

    def run(folder):
        rows = []
        with cut_module.read.keeping_datasets_open():
            for start, stop in parts:
                rows += cut_module.cut_chunk(plan, flat, tmp_path / folder / f"{start}-{stop}", start, stop)[0]
        return rows

    kept = buffers.reused
    handed = []

    def remembered(key, shape, dtype):
        handed.append(kept(key, shape, dtype))
        return handed[-1]

    keepers = (cut_module.read, cut_module.warp)  # the cut's modules that keep arrays
    for module in keepers:
        monkeypatch.setattr(module, "reused", remembered)
    clean = run("kept")
    assert any(a is not b and np.shares_memory(a, b) for a in handed for b in handed)  # reuse happened
    noise = np.random.default_rng(0)

    def noisy(key, shape, dtype):
        return noise.integers(0, 256, size=shape).astype(dtype)

    for module in keepers:
        monkeypatch.setattr(module, "reused", noisy)
    assert run("noisy") == clean and any(row[3] > 0 for row in clean)
    assert _tree_digest(tmp_path / "kept") == _tree_digest(tmp_path / "noisy")


def test_kept_arrays_grow_and_are_reused():
    from geotiles.buffers import release, reused

    release()
    small = reused("k", (2, 3), np.uint16)
    assert small.shape == (2, 3) and small.dtype == np.uint16 and small.flags.c_contiguous
    small[:] = 7
    again = reused("k", (3, 2), np.uint16)
    assert np.shares_memory(small, again) and (again == 7).all()  # contents are not cleared
    bigger = reused("k", (100, 100), np.float32)
    assert bigger.shape == (100, 100) and not np.shares_memory(small, bigger)
    assert not np.shares_memory(reused("other", (2, 3), np.uint16), reused("k", (2, 3), np.uint16))
    release()
    assert not np.shares_memory(reused("k", (2, 3), np.uint16), bigger)
