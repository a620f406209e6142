"""The cutter's renderer against the one it replaced (tests/cut_reference.py) on real rasters.

Same tiles, no visible change: mean absolute difference at most 2/255 and no shift, by the peak
of the cross-correlation, beyond 0.25 tile pixel. Tiles are PNG so that only rendering differs.
"""

from __future__ import annotations

import numpy as np
import pytest
import rasterio
from PIL import Image

from benchmarks.regions import SHARED_DATA
from geotiles.cut import CutOptions, cut_chunk, plan_cut, tile_path
from tests.cut_reference import reference_tiles

needs_shared_data = [
    pytest.mark.shared_data,
    pytest.mark.skipif(not SHARED_DATA.is_dir(), reason=f"{SHARED_DATA} is absent"),
]
NAIP = SHARED_DATA / "naip_5m" / "m_4709963_se_14_1_20090818.tif"


def peak_shift(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(rows, cols) by which ``a`` is ``b`` moved, from the cross-correlation peak of the grey
    images (Hann-windowed, so that the borders do not dominate), refined by a parabola per axis."""
    a, b = (x.astype(np.float64).mean(axis=2) for x in (a, b))
    window = np.outer(np.hanning(a.shape[0]), np.hanning(a.shape[1]))
    spectrum = np.fft.fft2((a - a.mean()) * window) * np.conj(np.fft.fft2((b - b.mean()) * window))
    corr = np.fft.fftshift(np.real(np.fft.ifft2(spectrum)))
    peak = np.array(np.unravel_index(np.argmax(corr), corr.shape))
    shift = (peak - np.array(corr.shape) // 2).astype(float)
    for axis in (0, 1):
        before, after = peak.copy(), peak.copy()
        before[axis] -= 1
        after[axis] = (after[axis] + 1) % corr.shape[axis]
        m, z, p = corr[tuple(before)], corr[tuple(peak)], corr[tuple(after)]
        shift[axis] += 0.5 * (m - p) / (m - 2 * z + p) if m - 2 * z + p != 0 else 0.0
    return shift


def test_peak_shift_finds_known_shifts():
    """The measure can fail: it sees a 1 px and a 0.5 px move of a textured image."""
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (64, 64, 3)).astype(np.float64)
    image = (image + np.roll(image, 1, 0) + np.roll(image, 1, 1)) / 3  # some spatial correlation
    moved = np.roll(image, 1, axis=1)
    assert peak_shift(moved, image) == pytest.approx([0, 1], abs=0.05)
    half = (image + moved) / 2  # linear interpolation half way: a 0.5 px move
    assert peak_shift(half, image) == pytest.approx([0, 0.5], abs=0.1)
    assert peak_shift(image, image) == pytest.approx([0, 0], abs=1e-9)


def _without_overviews(tmp_path):
    """NAIP has an overview, which GDAL's decimated reads use; a copy without one takes the path
    that decodes full resolution and decimates in memory."""
    with rasterio.open(NAIP) as src:
        profile, data, colours = src.profile, src.read(), src.colorinterp
    path = tmp_path / NAIP.name
    with rasterio.open(path, "w", **profile) as dst:
        dst.write(data)
        dst.colorinterp = colours
    return path


CASES = {
    # EPSG:3857 at 27.6 N, 0.132 m, decimated by 3 and 4; the black gaps are nodata.
    "banepa-3857": (lambda tmp: SHARED_DATA / "oam" / "banepa_13cm.tif",
                    CutOptions(scales=2, size_m=60, spacing_m=40, tile_px=128, nodata=0, image_format="png"), 3),
    # UTM 14N, 5 m, nodata tag, decimated by 1 and 2 (from the file's overview).
    "naip-utm": (lambda tmp: NAIP,
                 CutOptions(scales=2, size_m=200, scale_ratio=2, spacing_m=100, tile_px=32, image_format="png"), 7),
    # The same UTM raster without overviews: decimated in memory.
    "naip-utm-no-overviews": (_without_overviews,
                              CutOptions(scales=2, size_m=200, scale_ratio=2, spacing_m=100, tile_px=32,
                                         image_format="png"), 7),
}


@pytest.mark.parametrize("case", [
    pytest.param(c, marks=[*needs_shared_data, *([pytest.mark.slow] if c.startswith("banepa") else [])])
    for c in CASES
])
def test_tiles_match_the_previous_renderer(tmp_path, case):
    make_raster, options, step = CASES[case]
    plan = plan_cut([make_raster(tmp_path)], options)
    flat = np.arange(plan.grid.size)[::step]  # a spread of locations, to keep the test short
    kept, _ = cut_chunk(plan, flat, tmp_path / "tiles")
    new = {(location, source, scale): invalid for location, source, scale, invalid in kept}
    old = reference_tiles(plan, flat)
    # Only a tile at the nodata threshold may be kept by one renderer and not the other.
    assert len(set(new) ^ set(old)) <= 0.01 * len(old)
    ids = dict(zip(flat.tolist(), plan.grid.location_ids(flat)))
    differences, shifts = [], []
    for key in sorted(set(new) & set(old)):
        location, source, scale = key
        path = tile_path(plan.sources[source].source.epoch, scale, ids[location], options.image_format)
        got = np.asarray(Image.open(tmp_path / "tiles" / path)).reshape(old[key][0].shape)
        expected, invalid = old[key]
        assert new[key] == pytest.approx(invalid, abs=0.005)
        differences.append(np.abs(got.astype(np.int16) - expected).mean())
        if expected.std() >= 8:  # a flat (black, water) tile has no peak to find
            shifts.append(peak_shift(got, expected))
    assert len(differences) >= 50 and len(shifts) >= 0.5 * len(differences)
    assert np.mean(differences) <= 2.0, np.mean(differences)
    assert np.abs(shifts).max() <= 0.25, np.abs(shifts).max()
