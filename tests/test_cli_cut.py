"""`geotiles cut` through the command line: bad input gets one line, exit 1 (2 for usage), no output."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner
from rasterio.transform import from_origin

from geotiles.cli import main
from geotiles.index import read_index
from tests.rasters import position_raster, write_raster

SMALL = ["--scales", "2", "--size", "40", "--tile-px", "32", "-q"]


def _run(args):
    return CliRunner().invoke(main, args)


def _assert_clean_failure(result, tmp_path, *words):
    assert result.exit_code == 1, result.output
    message = result.output.strip()
    assert message.startswith("Error: ") and "\n" not in message, message
    for word in words:
        assert word in message, message
    assert not (tmp_path / "out").exists()
    assert not list(tmp_path.glob(".out.*"))


def test_cut_then_info(tmp_path):
    raster = position_raster(tmp_path / "r.tif", "EPSG:32633", 15.0, 47.0, 130, 1.0)
    result = _run(["cut", str(raster), "--out", str(tmp_path / "out"), *SMALL])
    assert result.exit_code == 0, result.output
    index = read_index(tmp_path / "out")
    assert len(index.tiles) == 2 * len(index.locations) > 0
    info = _run(["info", str(tmp_path / "out")])
    assert info.exit_code == 0 and str(len(index.locations)) in info.output


def test_not_a_raster(tmp_path):
    bogus = tmp_path / "notes.tif"
    bogus.write_text("not an image")
    _assert_clean_failure(_run(["cut", str(bogus), "--out", str(tmp_path / "out"), *SMALL]), tmp_path,
                          "notes.tif", "not a raster")


def test_missing_file(tmp_path):
    _assert_clean_failure(_run(["cut", str(tmp_path / "nope.tif"), "--out", str(tmp_path / "out"), *SMALL]),
                          tmp_path, "nope.tif", "no such file")


def test_no_georeferencing(tmp_path):
    data = np.zeros((3, 64, 64), np.uint8)
    plain = write_raster(tmp_path / "plain.tif", data, None, None)
    _assert_clean_failure(_run(["cut", str(plain), "--out", str(tmp_path / "out"), *SMALL]), tmp_path,
                          "plain.tif", "no georeferencing")


def test_smaller_than_one_tile(tmp_path):
    raster = position_raster(tmp_path / "tiny.tif", "EPSG:32633", 15.0, 47.0, 30, 1.0)
    _assert_clean_failure(_run(["cut", str(raster), "--out", str(tmp_path / "out"), *SMALL]), tmp_path,
                          "tiny.tif", "smaller than one 40 m tile")


def test_empty_valid_data(tmp_path):
    data = np.full((3, 100, 100), 9, np.uint8)
    raster = write_raster(tmp_path / "empty.tif", data, "EPSG:32633", from_origin(500000, 5200000, 1, 1), nodata=9)
    _assert_clean_failure(_run(["cut", str(raster), "--out", str(tmp_path / "out"), *SMALL]), tmp_path,
                          "empty.tif", "no valid data")


def test_unsupported_type(tmp_path):
    data = np.zeros((3, 100, 100), np.float64)
    raster = write_raster(tmp_path / "float.tif", data, "EPSG:32633", from_origin(500000, 5200000, 1, 1))
    _assert_clean_failure(_run(["cut", str(raster), "--out", str(tmp_path / "out"), *SMALL]), tmp_path,
                          "float.tif", "unsupported sample type float64")


def test_existing_output_without_overwrite(tmp_path):
    raster = position_raster(tmp_path / "r.tif", "EPSG:32633", 15.0, 47.0, 130, 1.0)
    assert _run(["cut", str(raster), "--out", str(tmp_path / "out"), *SMALL]).exit_code == 0
    before = sorted(p.name for p in (tmp_path / "out").rglob("*"))
    result = _run(["cut", str(raster), "--out", str(tmp_path / "out"), *SMALL])
    assert result.exit_code == 1 and "already exists" in result.output and "--overwrite" in result.output
    assert sorted(p.name for p in (tmp_path / "out").rglob("*")) == before
    again = _run(["cut", str(raster), "--out", str(tmp_path / "out"), *SMALL, "--overwrite"])
    assert again.exit_code == 0


@pytest.mark.parametrize("bad", [["--scales", "0"], ["--max-nodata", "1.5"], ["--spacing", "-3"], []])
def test_bad_values_exit_1_and_a_missing_option_2(tmp_path, bad):
    raster = position_raster(tmp_path / "r.tif", "EPSG:32633", 15.0, 47.0, 130, 1.0)
    args = ["cut", str(raster), *bad] if bad else ["cut", str(raster)]  # [] : --out missing
    if bad:
        args += ["--out", str(tmp_path / "out")]
    result = _run(args)
    assert result.exit_code == (1 if bad else 2), result.output
    assert not (tmp_path / "out").exists()
