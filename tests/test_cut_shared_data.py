"""geotiles cut on the real rasters of ../shared/data (skipped when that folder is absent)."""

from __future__ import annotations

import numpy as np
import pytest
import rasterio
import shapely
from PIL import Image
from pyproj import Geod, Transformer
from rasterio.transform import Affine

from benchmarks.regions import SHARED_DATA
from geotiles.cut import CutOptions, cut
from geotiles.index import read_index

pytestmark = [
    pytest.mark.shared_data,
    pytest.mark.skipif(not SHARED_DATA.is_dir(), reason=f"{SHARED_DATA} is absent"),
]
GEOD = Geod(ellps="WGS84")


@pytest.mark.slow
def test_banepa_footprints_are_their_size_on_the_ground(tmp_path):
    """EPSG:3857 at 27.6 N: a 60 m tile spans 60 / cos(27.6) = 67.7 projected units."""
    options = CutOptions(scales=2, size_m=60, spacing_m=40, tile_px=48, nodata=0)
    index = read_index(cut([SHARED_DATA / "oam" / "banepa_13cm.tif"], tmp_path / "out", options).parent)
    assert len(index.tiles) > 50
    for row in index.tiles.itertuples():
        corners = list(row.geometry.exterior.coords)[:4]
        for a, b in zip(corners, corners[1:] + corners[:1]):
            _, _, length = GEOD.inv(*a, *b)
            assert length == pytest.approx(options.footprint_m(row.scale), rel=0.01)
    # The black gaps (no nodata tag, hence --nodata 0) are skipped: no kept tile is mostly black.
    for row in index.tiles.sample(40, random_state=0).itertuples():
        pixels = np.asarray(Image.open(index.image_path(row.location)))
        assert (pixels.max(axis=2) < 8).mean() < 0.05


def test_naip_years_share_locations_and_align(tmp_path):
    years = [SHARED_DATA / "naip_5m" / "m_4709963_se_14_1_20090818.tif",
             SHARED_DATA / "naip_5m" / "m_4709963_se_14_1_20100629.tif"]
    options = CutOptions(scales=1, size_m=400, spacing_m=200, tile_px=64, image_format="png")
    index = read_index(cut(years, tmp_path / "out", options).parent)
    tiles = index.tiles
    assert set(tiles.epoch) == {"2009-08-18", "2010-06-29"}
    first = tiles[tiles.epoch == "2009-08-18"].set_index("location_id")
    second = tiles[tiles.epoch == "2010-06-29"].set_index("location_id")
    shared = first.index.intersection(second.index)
    assert len(shared) >= 0.9 * len(first)
    assert np.array_equal(first.loc[shared, "lon"], second.loc[shared, "lon"])
    assert np.array_equal(first.loc[shared, "lat"], second.loc[shared, "lat"])

    # Aligned by georeferencing: a location's two years look alike (same fields and roads), far
    # more than the same tile of one year against a neighbouring location of the other.
    def pixels(row):
        return np.asarray(Image.open(index.image_path(row.location)), np.float32).mean(axis=2).ravel()

    same, shifted = [], []
    ids = list(shared)
    for a, b in zip(ids, ids[1:]):
        same.append(np.corrcoef(pixels(first.loc[a]), pixels(second.loc[a]))[0, 1])
        shifted.append(np.corrcoef(pixels(first.loc[a]), pixels(second.loc[b]))[0, 1])
    assert np.median(same) > 0.5 and np.median(same) > np.median(shifted) + 0.3

    # The centre agrees with an independent transform of the grid's raster position.
    with rasterio.open(years[0]) as src:
        to_utm = Transformer.from_crs("EPSG:4326", src.crs, always_xy=True)
        x, y = to_utm.transform(first.lon.to_numpy(), first.lat.to_numpy())
        assert (x > src.bounds.left).all() and (x < src.bounds.right).all()
        assert (y > src.bounds.bottom).all() and (y < src.bounds.top).all()


def test_massgis_nodata_areas_are_skipped(tmp_path):
    """The shipped MassGIS tile has (almost) no 255 pixels, so a 300 m block of them is painted in
    a copy that keeps the file's own nodata=255 tag; tiles over it must be skipped."""
    source = SHARED_DATA / "massgis_1m" / "22978945_15.tif"
    painted = tmp_path / "massgis_painted.tif"
    with rasterio.open(source) as src:
        profile, data = src.profile, src.read()
        assert src.nodata == 255
        data[:, 200:500, 300:600] = 255
        block = shapely.box(*rasterio.transform.array_bounds(300, 300, src.transform @ Affine.translation(300, 200)))
        crs = src.crs
    with rasterio.open(painted, "w", **profile) as dst:
        dst.write(data)
    options = CutOptions(scales=1, size_m=100, spacing_m=50, tile_px=32)
    index = read_index(cut([painted], tmp_path / "out", options).parent)
    to_crs = Transformer.from_crs("EPSG:4326", crs, always_xy=True)
    for row in index.tiles.itertuples():
        footprint = shapely.transform(row.geometry, to_crs.transform, interleaved=False)
        overlap = footprint.intersection(block).area / footprint.area
        assert overlap <= options.max_invalid + 0.02
    assert len(index.tiles) > 100
    # Had the block not been skipped, about (300/50)^2 = 36 locations would cover it.
    total_grid = index.meta["grid"]["rows"] * index.meta["grid"]["cols"]
    assert total_grid - len(index.locations) >= 25


def test_massgis_uint16_holding_8_bit_values_is_taken_as_is(tmp_path):
    options = CutOptions(scales=1, size_m=200, spacing_m=200, tile_px=32)
    index = read_index(cut([SHARED_DATA / "massgis_1m" / "23429155_15.tif"], tmp_path / "out", options).parent)
    assert index.meta["inputs"][0]["scaling"] == [0.0, 255.0]
    assert len(index.tiles) > 10


def test_a_band_of_a_chunk_gives_the_chunks_own_tiles(tmp_path, monkeypatch):
    """A work unit of a few rows of a chunk decodes only its rows of the chunk's window; its
    tiles are the bytes the whole chunk gives (Banepa: EPSG:3857, decimated by 5 and 6, black
    areas as nodata), and so are its kept rows."""
    import geotiles.cut as cut_module

    monkeypatch.setattr(cut_module.plan, "CHUNK_BUFFER_PX", 100)
    options = CutOptions(scales=2, size_m=100, spacing_m=25, tile_px=32, max_invalid=0.3, nodata=0)
    plan = cut_module.plan_cut([SHARED_DATA / "oam" / "banepa_13cm.tif"], options)
    chunks = plan.chunks()
    compared = 0
    for flat in chunks[::4]:
        width = len(np.unique(flat % plan.grid.cols))
        rows = len(flat) // width
        whole, _ = cut_module.cut_chunk(plan, flat, tmp_path / "whole")
        banded = []
        for start, stop in [(0, width), (width, (rows // 2) * width), ((rows // 2) * width, len(flat))]:
            if start < stop:
                banded += cut_module.cut_chunk(plan, flat, tmp_path / "bands", start, stop)[0]
        assert sorted(banded) == sorted(whole)
        compared += len(whole)
    files = sorted(p.relative_to(tmp_path / "whole") for p in (tmp_path / "whole").rglob("*.jpg"))
    assert len(files) == compared > 100
    for relative in files:
        assert (tmp_path / "bands" / relative).read_bytes() == (tmp_path / "whole" / relative).read_bytes()


@pytest.mark.slow
def test_two_workers_give_the_bytes_and_tables_of_one(tmp_path, monkeypatch):
    """--workers 2 runs the same chunks, the last two split into bands of rows: the same tables
    and the same tile bytes as one worker, on a real raster with nodata."""
    import geotiles.cut as cut_module
    from tests.test_cut_dask import _same_dataset

    monkeypatch.setattr(cut_module.plan, "CHUNK_BUFFER_PX", 100)
    raster = SHARED_DATA / "massgis_1m" / "22978945_15.tif"
    options = CutOptions(scales=2, size_m=100, spacing_m=25, tile_px=32)
    units = cut_module.work_units(cut_module.plan_cut([raster], options), 2)
    assert sum(unit.stop - unit.start < len(unit.flat) for unit in units) == 4  # two chunks, two bands each
    cut([raster], tmp_path / "one", options)
    cut([raster], tmp_path / "two", options, workers=2)
    _same_dataset(tmp_path / "one", tmp_path / "two")
