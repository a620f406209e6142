"""`geotiles degrade`: georeferencing against pyproj, the shift measured by correlation, empty
areas, 16-bit input against its own linear scaling, and the windowed output against the whole
raster processed at once."""

from __future__ import annotations

import dataclasses
import hashlib

import cv2
import numpy as np
import pytest
import rasterio
from click.testing import CliRunner
from pyproj import Geod, Transformer
from rasterio.enums import ColorInterp
from rasterio.transform import from_origin
from rasterio.warp import Resampling, reproject
from rasterio.windows import Window
from scipy import ndimage

from geotiles.cli import main
from geotiles.degrade import (
    DegradeSettings,
    degrade,
    degrade_pixels,
    output_grid,
    resample_block,
)
from tests.rasters import position_raster, write_raster

# Every effect off: what remains is the area-average resampling.
IDENTITY = dict(blur_sigma_px=0.0, saturation=1.0, white_balance=(1.0, 1.0, 1.0), gamma=1.0,
                black_level=0.0, white_level=1.0, noise_sigma=0.0, jpeg_quality=None)


def texture_raster(path, crs, origin, res, n, *, seed=0, dtype=np.uint8, **profile):
    """A smooth random RGB texture (features a few metres across): correlation finds it."""
    rng = np.random.default_rng(seed)
    smooth = ndimage.gaussian_filter(rng.normal(size=(3, n, n)), sigma=(0, 6, 6))
    data = 20 + 215 * (smooth - smooth.min()) / (smooth.max() - smooth.min())
    return write_raster(path, data.astype(dtype), crs, from_origin(*origin, res, res), **profile)


def test_georeferencing_matches_pyproj(tmp_path):
    lon, lat = 85.52, 27.63  # Banepa: EPSG:3857 units are 1.13 ground metres here
    ortho = position_raster(tmp_path / "ortho.tif", "EPSG:3857", lon, lat, extent_m=40, res_m=0.25,
                            ground_units=1 / np.cos(np.radians(lat)))
    with rasterio.open(ortho) as src:
        left, bottom, right, top = src.bounds
    # the input bounds' outline, densified, in the output CRS (pyproj as the truth)
    edge = np.linspace(0, 1, 50)
    xs = np.concatenate([left + (right - left) * edge, np.full(50, right),
                         left + (right - left) * edge, np.full(50, left)])
    ys = np.concatenate([np.full(50, bottom), bottom + (top - bottom) * edge,
                         np.full(50, top), bottom + (top - bottom) * edge])
    for crs, epsg in (("utm", 32645), ("EPSG:3857", 3857)):
        target = tmp_path / f"sat_{epsg}.tif"
        degrade(ortho, target, DegradeSettings(gsd_m=0.5, crs=crs))
        # CRS units per ground metre at the centre: WGS84 ellipsoid distances (pyproj.Geod)
        to_crs = Transformer.from_crs("EPSG:4326", f"EPSG:{epsg}", always_xy=True)
        cx, cy = to_crs.transform(lon, lat)
        (lon1, lon2), (lat1, lat2) = to_crs.transform([cx, cx + 1], [cy, cy], direction="INVERSE")
        per_east = 1 / Geod(ellps="WGS84").inv(lon1, lat1, lon2, lat2)[2]
        (lon1, lon2), (lat1, lat2) = to_crs.transform([cx, cx], [cy, cy + 1], direction="INVERSE")
        per_north = 1 / Geod(ellps="WGS84").inv(lon1, lat1, lon2, lat2)[2]
        with rasterio.open(target) as sat:
            assert sat.crs.to_epsg() == epsg and sat.nodata == 0 and sat.dtypes == ("uint8",) * 3
            assert sat.res[0] == pytest.approx(0.5 * per_east, rel=1e-5)
            assert sat.res[1] == pytest.approx(0.5 * per_north, rel=1e-5)
            assert sat.profile["tiled"] and sat.compression.name == "deflate"
            out = sat.bounds
            res = sat.res
        tx, ty = Transformer.from_crs("EPSG:3857", f"EPSG:{epsg}", always_xy=True).transform(xs, ys)
        # the grid starts at the outline's west and north and covers it to within 1 cm (GDAL's
        # own outline), with less than a pixel to spare east and south (whole pixels)
        assert out.left == pytest.approx(tx.min(), abs=0.01)
        assert out.top == pytest.approx(ty.max(), abs=0.01)
        assert -0.01 <= out.right - tx.max() < res[0] and -0.01 <= ty.min() - out.bottom < res[1]
    assert not list(tmp_path.glob(".*partial*")) and not list(tmp_path.glob(".*.lock"))


def test_shift_moves_features_by_the_stated_metres(tmp_path):
    res, n = 0.25, 400  # 100 m of UTM 33N ground at 0.25 m
    crs, origin = "EPSG:32633", (500_000.0, 5_000_000.0)
    ortho = texture_raster(tmp_path / "ortho.tif", crs, origin, res, n)
    shift = (3.1, -1.9)  # east, north metres: not whole pixels of either grid
    target = degrade(ortho, tmp_path / "sat.tif",
                     DegradeSettings(crs="EPSG:3857", shift_m=shift)).path  # every effect on
    with rasterio.open(ortho) as src:
        reference = src.read(2).astype(np.float32)
    back = np.zeros((n, n), np.float32)
    with rasterio.open(target) as sat:  # the satellite version, where its georeferencing says
        reproject(rasterio.band(sat, 2), back, dst_transform=from_origin(*origin, res, res),
                  dst_crs=crs, resampling=Resampling.bilinear)
    # normalised cross-correlation of the input's centre over +-20 px of the satellite version
    search, border = 20, 80
    template = reference[border:n - border, border:n - border]
    scores = cv2.matchTemplate(back[border - search:n - border + search,
                                    border - search:n - border + search], template, cv2.TM_CCOEFF_NORMED)
    row, col = np.unravel_index(np.argmax(scores), scores.shape)

    def vertex(below, at, above):  # the parabola's peak through three scores
        return 0.5 * (below - above) / (below - 2 * at + above)

    dx = col - search + vertex(*scores[row, col - 1:col + 2])
    dy = row - search + vertex(*scores[row - 1:row + 2, col])
    # +x is east, +row is south: features moved 3.1 m east and 1.9 m south
    assert dx * res == pytest.approx(shift[0], abs=0.05)
    assert -dy * res == pytest.approx(shift[1], abs=0.05)


def test_empty_areas_stay_empty_alpha_and_tag(tmp_path):
    res, n = 0.25, 200
    crs, origin = "EPSG:32633", (500_000.0, 5_000_000.0)
    rgb = np.asarray(rasterio.open(texture_raster(tmp_path / "t.tif", crs, origin, res, n)).read())
    rows, cols = np.mgrid[0:n, 0:n]
    empty = (cols < 60) | ((rows - 130) ** 2 + (cols - 130) ** 2 < 40 ** 2)  # west strip, a disc
    alpha = np.where(empty, 0, 255).astype(np.uint8)
    ortho = write_raster(tmp_path / "alpha.tif", np.concatenate([rgb, alpha[None]]), crs,
                         from_origin(*origin, res, res),
                         colorinterp=[ColorInterp.red, ColorInterp.green, ColorInterp.blue,
                                      ColorInterp.alpha])
    target = degrade(ortho, tmp_path / "sat.tif", DegradeSettings(crs=crs, block_px=32)).path
    with rasterio.open(target) as sat:
        pixels = sat.read()
        t = sat.transform
    sat_rows, sat_cols = np.mgrid[0:pixels.shape[1], 0:pixels.shape[2]]
    # each output pixel's centre in the source's pixel grid (same CRS, 2 source px per output px)
    x, y = t @ (sat_cols + 0.5, sat_rows + 0.5)
    src_cols, src_rows = (x - origin[0]) / res, (origin[1] - y) / res
    inside = (src_cols > 1) & (src_cols < n - 1) & (src_rows > 1) & (src_rows < n - 1)
    hole = (src_cols < 60) | ((src_rows - 130) ** 2 + (src_cols - 130) ** 2 < 40 ** 2)
    near_edge = ((np.abs(src_cols - 60) < 1.5)
                 | (np.abs(np.hypot(src_rows - 130, src_cols - 130) - 40) < 1.5))
    nothing = (pixels == 0).all(axis=0)
    assert ((pixels == 0).any(axis=0) == nothing).all()  # no pixel is half empty
    assert nothing[inside & hole & ~near_edge].all()
    assert not nothing[inside & ~hole & ~near_edge].any()

    # a nodata tag declared by --nodata on a file without one gives the same empty areas
    tagged = rgb.copy()
    tagged[:, empty] = 0
    write_raster(tmp_path / "black.tif", tagged, crs, from_origin(*origin, res, res))
    result = CliRunner().invoke(main, ["degrade", str(tmp_path / "black.tif"), "--out",
                                       str(tmp_path / "black_sat.tif"), "--crs", crs, "--nodata", "0"])
    assert result.exit_code == 0, result.output
    with rasterio.open(tmp_path / "black_sat.tif") as sat:
        assert ((sat.read() == 0).all(axis=0) == nothing).mean() > 0.99


def test_16_bit_input_is_scaled_like_cut(tmp_path):
    res, n = 0.25, 200
    crs, origin = "EPSG:32633", (500_000.0, 5_000_000.0)
    # an east-west ramp 1000..3000 in every band, nodata 0 in a northern strip
    ramp = np.broadcast_to(np.linspace(1000, 3000, n), (n, n)).astype(np.uint16)
    data = np.stack([ramp] * 3).copy()
    data[:, :30] = 0
    ortho = write_raster(tmp_path / "wide.tif", data, crs, from_origin(*origin, res, res), nodata=0)
    low, high = np.percentile(ramp[30:], [0.1, 99.9])  # geotiles.raster's rule, by hand
    target = degrade(ortho, tmp_path / "sat.tif", DegradeSettings(crs=crs, **IDENTITY)).path
    with rasterio.open(target) as sat:
        pixels = sat.read(1).astype(np.float64)
        t = sat.transform
    cols = np.arange(pixels.shape[1])
    x = t.c + (cols + 0.5) * t.a
    source_col = (x - origin[0]) / res - 0.5  # the ramp is linear: the area average is its centre
    expected = (1000 + 2000 * source_col / (n - 1) - low) * 255 / (high - low)
    rows = (t.f - (np.arange(pixels.shape[0]) + 0.5) * -t.e - origin[1]) / -res
    body = pixels[(rows > 32) & (rows < n - 2)][:, 2:-2]
    assert np.abs(body - np.clip(np.maximum(expected[2:-2], 1), 0, 255)).max() <= 1.0
    assert (pixels[rows < 28] == 0).all()


def _digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _blockwise_and_whole(ortho, settings, out):
    """The file written block by block, and the same effects on the whole raster at once."""
    from geotiles.raster import open_source

    degrade(ortho, out, settings, nodata=0)
    source = open_source(ortho, nodata=0)
    with source.open() as dataset:
        grid = output_grid(dataset, settings)
        rgb, valid = resample_block(dataset, source, grid, Window(0, 0, grid.width, grid.height), 1)
    with rasterio.open(out) as sat:
        blockwise = np.moveaxis(sat.read(), 0, -1)
    assert grid.width > 3 * settings.block_px and grid.height > 3 * settings.block_px
    assert ((blockwise == 0).all(axis=-1) == ~valid).all()
    return blockwise.astype(int), degrade_pixels(rgb, valid, settings).astype(int)


def test_windowed_output_is_the_whole_raster_at_once(tmp_path):
    lon, lat = 85.52, 27.63
    ortho = position_raster(tmp_path / "ortho.tif", "EPSG:3857", lon, lat, extent_m=60, res_m=0.2,
                            ground_units=1 / np.cos(np.radians(lat)))
    with rasterio.open(ortho, "r+") as dataset:  # smooth content and an empty corner
        texture_raster(tmp_path / "t.tif", dataset.crs, (1000.0, 2000.0), 1, dataset.width)
        with rasterio.open(tmp_path / "t.tif") as made:
            texture = made.read()
        texture[:, :60, :90] = 0
        dataset.write(texture)
    # Blocks of 32 px: 4 x 4 of them. The warper's averages of a block and of the whole raster
    # differ by float rounding only (about 0.002 of a level), which flips the rounding to 8
    # bits of a few pixels by one level; everything else (blur within the margin, noise by
    # position, colour per pixel) is the same.
    without_jpeg = DegradeSettings(block_px=32, seed=3, jpeg_quality=None)
    blockwise, whole = _blockwise_and_whole(ortho, without_jpeg, tmp_path / "a.tif")
    flipped = (blockwise != whole).any(axis=-1)
    assert np.abs(blockwise - whole).max() <= 1 and flipped.mean() < 0.005
    # The JPEG round trip codes the same 16 px blocks either way (blocks start on that grid),
    # so it adds no difference of its own: differences stay in the 16 px JPEG blocks (and the
    # next pixel, which chroma upsampling reads) where a level flipped before it.
    blockwise, whole = _blockwise_and_whole(ortho, dataclasses.replace(without_jpeg, jpeg_quality=50),
                                            tmp_path / "b.tif")
    touched = np.zeros_like(flipped)
    for row, col in np.argwhere(flipped) // 16 * 16:  # the JPEG block of each flip
        touched[max(0, row - 1):row + 17, max(0, col - 1):col + 17] = True
    differs = (blockwise != whole).any(axis=-1)
    assert not (differs & ~touched).any()
    assert differs.mean() < 0.05

    # a seed gives the same bytes; another seed other noise
    settings = DegradeSettings(block_px=32, seed=3)
    again = degrade(ortho, tmp_path / "again.tif", settings, nodata=0).path
    assert _digest(again) == _digest(tmp_path / "b.tif")
    other = degrade(ortho, tmp_path / "other.tif", DegradeSettings(block_px=32, seed=4), nodata=0).path
    assert _digest(other) != _digest(again)


def _peak_bytes(ortho, out, settings) -> int:
    import tracemalloc

    tracemalloc.start()  # numpy reports its allocations to tracemalloc
    try:
        degrade(ortho, out, settings)
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


@pytest.mark.slow
def test_memory_is_bounded_by_the_block_not_the_raster(tmp_path):
    def pattern_raster(n):
        rows, cols = np.indices((n, n))
        pattern = (127 + 100 * np.sin(rows / 7.0) * np.cos(cols / 11.0)).astype(np.uint8)
        return write_raster(tmp_path / f"{n}.tif", np.stack([pattern] * 3), "EPSG:32633",
                            from_origin(500_000.0, 5_000_000.0, 0.125, 0.125), tiled=True,
                            blockxsize=256, blockysize=256)

    settings = DegradeSettings(crs="EPSG:32633", block_px=64)
    degrade(pattern_raster(64), tmp_path / "first.tif", settings)  # one-time allocations
    # 96 m and 192 m of ground at 0.125 m: both have whole blocks with margins inside
    peaks = {n: _peak_bytes(pattern_raster(n), tmp_path / f"sat{n}.tif", settings)
             for n in (768, 1536)}
    # Four times the raster, the same peak (measured 8.0 and 8.1 MB; a whole-raster read would
    # quadruple it), and well below the larger raster's samples as float RGB (28 MB).
    assert peaks[1536] < 1.1 * peaks[768]
    assert peaks[1536] < 0.5 * 3 * 1536 * 1536 * 4
