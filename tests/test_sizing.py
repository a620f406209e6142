"""Settings fitted to a region's size (g2cl.pipeline.sizing), against geometry worked out by hand, and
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

from g2cl.pipeline.sizing import (
    Camera,
    Geometry,
    fit_geometry,
    fit_training,
    grid_locations,
)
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
    training = fit_training(259, 64, 2, 12)
    assert (training.batch_size, training.epochs, training.steps_per_epoch) == (64, 12, 8)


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
    # 16 locations: batches of 4 locations (8 pairs), 4 steps; 96 steps need 24 epochs.
    assert fit_training(16, 64, 2, 12) == type(fit_training(16, 64, 2, 12))(8, 24, 4)
    # 6 locations: one batch of 4 an epoch; 96 epochs capped at 4 x 12.
    six = fit_training(6, 64, 2, 12)
    assert (six.batch_size, six.epochs, six.steps_per_epoch) == (8, 48, 1)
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
    assert "budget: --image-size given and --epochs given, not fitted" in report


def decimated(target: Path, step: int) -> Path:
    """The sample orthophoto with every ``step``-th pixel: the same ground, ``step`` times coarser."""
    from rasterio.transform import Affine

    with rasterio.open(SAMPLE) as source:
        pixels = source.read()[:, ::step, ::step]
        profile = {**source.profile, "width": pixels.shape[2], "height": pixels.shape[1],
                   "transform": source.transform @ Affine.scale(step)}
        for key in ("blockxsize", "blockysize", "tiled"):  # the decimated size fits no block
            profile.pop(key, None)
        with rasterio.open(target, "w", **profile) as out:
            out.write(pixels)
    return target


def test_the_budget_follows_the_maps_resolution_against_the_views(tmp_path):
    from pyproj import Transformer

    from g2cl.pipeline.fitting import fit_budget_to_map, raster_gsd_m, resolution_gap
    from g2cl.pipeline.presets import PRESETS

    # EPSG:3857 stretches both axes by 1 / cos(latitude): a pixel is res * cos(lat) on the ground,
    # to within the sphere's difference from the ellipsoid (a few tenths of a percent).
    with rasterio.open(SAMPLE) as source:
        x, y = source.transform @ (source.width / 2, source.height / 2)
        res = source.res[0]
    lat = Transformer.from_crs("EPSG:3857", "EPSG:4326", always_xy=True).transform(x, y)[1]
    sample_gsd = res * math.cos(math.radians(lat))
    assert raster_gsd_m(SAMPLE, None) == pytest.approx(sample_gsd, rel=5e-3)

    preset = PRESETS["default"]  # 62 m tiles at 128 px: the encoder's pixel is 0.484 m
    same, why = fit_budget_to_map(preset, [SAMPLE], SAMPLE, None, {})
    assert same == preset and "1.00 times coarser" in why and "under 1.5" in why

    coarse = decimated(tmp_path / "coarse.tif", 4)  # 1.06 m pixels against 0.26 m views
    gap = resolution_gap(preset, [SAMPLE, coarse], SAMPLE, None)[0]
    assert gap == pytest.approx(4 * sample_gsd / max(sample_gsd, 62 / 128), rel=5e-3) and gap > 1.5
    fitted, why = fit_budget_to_map(preset, [SAMPLE, coarse], SAMPLE, None, {})
    assert (fitted.image_size, fitted.epochs) == (64, 8 * preset.epochs)
    assert (fitted.appearance_strength, fitted.appearance_probability) == (1.5, 0.8)
    assert f"{gap:.2f} times coarser" in why and "64 px images for 96 epochs" in why
    assert "strength 1.5 on 80% of the tiles" in why
    assert fitted.batch_norm == "per-view" and "its own batch-norm statistics" in why
    assert fitted.appearance_mix == 0.5 and "50% of those with a second gap" in why
    # What the region's training then runs with: the fitted budget and randomisation.
    from g2cl.pipeline.region import training_config

    config = training_config(fitted, tmp_path, 96, 64, "cpu", tmp_path / "cache")
    assert (config.image_size, config.epochs, config.appearance_strength,
            config.appearance_probability, config.batch_norm,
            config.appearance_mix) == (64, 96, 1.5, 0.8, "per-view", 0.5)
    plain = training_config(same, tmp_path, 12, 64, "cpu", tmp_path / "cache")
    assert (plain.appearance_strength, plain.appearance_probability,
            plain.batch_norm, plain.appearance_mix) == (1.0, 0.5, "shared", 0.0)
    # A map only a little coarser than the encoder's pixel keeps the preset (2 x 0.26 m < 0.48 m).
    slightly = decimated(tmp_path / "slightly.tif", 2)
    assert fit_budget_to_map(preset, [slightly], SAMPLE, None, {})[0] == preset
    kept, why = fit_budget_to_map(preset, [coarse], SAMPLE, None, {"epochs": 5})
    assert kept == preset and "--epochs given" in why
