"""Settings fitted to a region's size (g2cl.sizing), against geometry worked out by hand, and
the region pipeline on 150 x 150 m and 230 x 250 m windows of the embedded sample orthophoto."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import rasterio
from rasterio.windows import Window

from g2cl.sizing import Camera, Geometry, fit_geometry, fit_training, grid_locations
from geotiles.errors import InputError

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample" / "banepa_sample.tif"
# The region pipeline's default preset: 62 m tiles every 20 m, 2 scales (ratio 1.2), views from
# 80-100 m with a 72 degree field of view on a 256 x 192 frame, 5 m jitter, 40 m buffer.
PRESET = Geometry(62.0, 20.0, (80.0, 90.0, 100.0), 5.0, 40.0)
CAMERA = Camera(72.0, 192 / 256, 1.2)
# From 100 m the frame is 200 tan 36 = 145.31 m wide and 108.98 m high, its diagonal 181.64 m;
# with 5 m of jitter either way a location needs 191.64 m (the 74.4 m tile needs less).
REACH_AT_1 = 2 * 100 * math.tan(math.radians(36)) * 1.25 + 10


def hand_count(width, height, factor):
    reach, spacing = REACH_AT_1 * factor, 20.0 * factor
    along = [0 if side < reach else math.floor((side - reach) / spacing + 1e-9) + 1
             for side in (width, height)]
    return along[0] * along[1]


def test_a_region_as_large_as_banepa_keeps_the_preset():
    fit = fit_geometry(745, 541, PRESET, CAMERA)
    assert fit.factor == 1.0 and fit.geometry == PRESET
    assert fit.locations == hand_count(745, 541, 1.0) == 28 * 18
    training = fit_training(259, 64, 2, 96)
    assert (training.batch_size, training.epochs, training.steps_per_epoch) == (64, 96, 8)


@pytest.mark.parametrize("width, height", [(150, 150), (230, 250)])
def test_small_regions_scale_the_geometry_until_a_10_by_10_grid_fits(width, height):
    fit = fit_geometry(width, height, PRESET, CAMERA)
    assert hand_count(width, height, fit.factor) >= 100 > hand_count(width, height, fit.factor + 0.01)
    assert fit.locations == grid_locations(width, height, fit.geometry, CAMERA)
    g = fit.geometry
    assert g.size_m / 62 == g.spacing_m / 20 == g.altitudes_m[-1] / 100 == g.buffer_m / 40 \
        == pytest.approx(fit.factor)
    if (width, height) == (150, 150):
        # (150 - 191.64 f) / (20 f) >= 9 gives f <= 150 / 371.64 = 0.4036: 0.40
        assert fit.factor == 0.40


def test_a_region_too_small_even_for_low_views_says_what_would_do():
    with pytest.raises(InputError, match=r"40 x 40 m .* of at least \d+ x \d+ m would do"):
        fit_geometry(40, 40, PRESET, CAMERA)


def test_batches_and_epochs_follow_the_training_locations():
    # 16 locations: batches of 4 locations (8 pairs), 4 steps; 768 steps need 192 epochs.
    assert fit_training(16, 64, 2, 96) == type(fit_training(16, 64, 2, 96))(8, 192, 4)
    # 6 locations: one batch of 4 an epoch; 768 epochs capped at 4 x 96.
    six = fit_training(6, 64, 2, 96)
    assert (six.batch_size, six.epochs, six.steps_per_epoch) == (8, 384, 1)
    # The quick preset (6 epochs) on 72 locations: 4 steps of 16, 192 epochs capped at 24.
    quick = fit_training(72, 32, 2, 6)
    assert (quick.batch_size, quick.epochs, quick.steps_per_epoch) == (32, 24, 4)
    with pytest.raises(InputError, match="leaves 3 training location.*at least 4: use more"):
        fit_training(3, 64, 2, 12, advice="use more")


def crop(target: Path, width_m: float, height_m: float) -> Path:
    """A centred window of the sample orthophoto, ``width_m`` x ``height_m`` on the ground
    (EPSG:3857 units are ground metres / cos(latitude))."""
    with rasterio.open(SAMPLE) as source:
        scale = math.cos(math.radians(27.63))
        cols, rows = round(width_m / (source.res[0] * scale)), round(height_m / (source.res[1] * scale))
        window = Window((source.width - cols) // 2, (source.height - rows) // 2, cols, rows)
        profile = {**source.profile, "width": cols, "height": rows,
                   "transform": source.window_transform(window)}
        with rasterio.open(target, "w", **profile) as out:
            out.write(source.read(window=window))
    return target


@pytest.mark.slow
@pytest.mark.parametrize("width, height", [(150, 150), (230, 250)])
def test_the_default_pipeline_completes_on_a_small_orthophoto(tmp_path, width, height):
    ortho = crop(tmp_path / "small.tif", width, height)
    run = tmp_path / "run"
    result = subprocess.run([sys.executable, str(ROOT / "pipelines" / "train_region.py"), ortho,
                             "--out", run, "--image-size", "32", "--epochs", "1",
                             "--device", "cpu"], capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    state = json.loads((run / "pipeline.json").read_text())
    preset, train = state["settings"]["preset"], state["done"]["train"]
    assert preset["spacing_m"] < 20 and max(preset["altitudes_m"]) < 100  # scaled to fit
    assert train["batch_size"] < 64 and train["epochs"] == 1
    metrics = json.loads((run / "eval" / "metrics.json").read_text())
    assert metrics["queries"] > 0
    report = (run / "report.md").read_text()
    assert "## Settings fitted to the region" in report and f"batch {train['batch_size']} pairs" in report
