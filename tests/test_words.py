"""Errors in the caller's words: the library names its Python arguments, a command line names its
own flags (geotiles.errors.InputError.worded), for the same fault."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from click.testing import CliRunner
from rasterio.transform import from_origin

from geotiles.cli import main as geotiles_main
from geotiles.cut import CutOptions, cut
from geotiles.errors import InputError
from geotiles.outputs import OutputExists
from tests.rasters import write_raster
from tests.test_evaluate import checkpoint, write_dataset  # noqa: F401 (a fixture)


def test_an_error_reads_in_python_words_and_rewords_in_flags():
    error = InputError("a.tif", "raise {spacing_m} or pass {force}",
                       arguments={"spacing_m": "spacing_m", "force": "force=True"})
    assert str(error) == "a.tif: raise spacing_m or pass force=True"
    worded = error.worded({"spacing_m": "--spacing", "force": "--force"})
    assert str(worded) == "a.tif: raise --spacing or pass --force"
    # Words it is not given stay Python's; the kind survives rewording and pickling (workers).
    assert str(error.worded({"force": "--force"})) == "a.tif: raise spacing_m or pass --force"
    exists = OutputExists("x", "holds {what}", arguments={"what": "what={1}"})
    assert type(exists.worded({})) is OutputExists and str(exists) == "x: holds what={1}"
    assert str(pickle.loads(pickle.dumps(error)).worded({"force": "-f"})) == (
        "a.tif: raise spacing_m or pass -f")
    assert InputError(None, "no {braces} here").problem == "no {braces} here"


@pytest.fixture
def raster(tmp_path):
    data = np.random.default_rng(0).integers(0, 255, (3, 200, 200), dtype=np.uint8)
    return write_raster(tmp_path / "ortho.tif", data, "EPSG:32632", from_origin(500000, 5000000, 1, 1))


def test_a_plan_past_the_sane_size_names_arguments_or_flags(tmp_path, raster):
    with pytest.raises(InputError) as python:
        cut([raster], tmp_path / "o", CutOptions(spacing_m=0.001, size_m=60))
    assert "raise spacing_m or lower scales, or pass force=True" in str(python.value)
    result = CliRunner().invoke(geotiles_main, ["cut", str(raster), "--out", str(tmp_path / "o"),
                                                "--spacing", "0.001", "--size", "60"])
    assert result.exit_code == 1
    assert "raise --spacing or lower --scales, or pass --force" in result.output
    assert "spacing_m" not in result.output and "force=True" not in result.output


def test_a_missing_heading_names_arguments_in_python_and_flags_on_the_command_line(
        tmp_path, checkpoint):  # noqa: F811 (the fixture)
    from g2cl.cli import main as g2cl_main
    from g2cl.deploy.engines import load_engine
    from g2cl.position.localise import localise
    from g2cl.search.map import SearchMap
    from geotiles.index import read_index

    dataset = write_dataset(tmp_path / "data")
    engine = load_engine(checkpoint)
    view = dataset / "uav_L0_80.jpg"  # a plain JPEG: no DJI yaw
    with pytest.raises(InputError) as python:
        localise(engine, SearchMap.from_index(engine, read_index(dataset)), [view])
    assert "give it with headings=..., or pass unrotated=True" in str(python.value)
    result = CliRunner().invoke(g2cl_main, ["localise", str(view), "--checkpoint", str(checkpoint),
                                            "--index", str(dataset), "--out", str(tmp_path / "x.csv")])
    assert result.exit_code == 1
    assert "give it with --heading DEG|unknown, or pass --unrotated" in result.output
