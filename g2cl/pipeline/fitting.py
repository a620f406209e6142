"""A region run's settings fitted to its size (g2cl.sizing): the ground geometry to the
orthophoto before cutting, the batch and the epochs to the training locations the split left,
and the section of report.md that says what was chosen and why."""

from __future__ import annotations

from pathlib import Path

from g2cl.config import TrainConfig
from g2cl.sizing import Camera, Geometry, fit_geometry, fit_training, with_geometry
from geotiles.cut import CutOptions
from geotiles.errors import InputError
from geotiles.index import read_index
from geotiles.outputs import write_text_atomic

from .presets import Preset
from .run import Run, log

# Options that fix the geometry (then it is not fitted) and the training size.
GEOMETRY_OPTIONS = ("size_m", "spacing_m", "altitudes_m", "buffer_m")


def ortho_ground_size(ortho, nodata: float | None) -> tuple[float, float]:
    """Width and height in ground metres of the orthophoto's valid pixels' bounds."""
    from geotiles.grid import region_crs, to_ground
    from geotiles.raster import open_source, valid_pixel_bounds

    source = open_source(ortho, nodata)
    with source.open() as dataset:
        crs = dataset.crs
    bounds = valid_pixel_bounds(source)
    if bounds is None:
        raise InputError(ortho, "has no valid pixel")
    left, bottom, right, top = to_ground(crs, bounds, region_crs([(crs, bounds)]))
    return right - left, top - bottom


def fit_preset_to_region(preset: Preset, ortho, nodata: float | None, given: dict) -> Preset:
    """The preset with its ground geometry scaled to the orthophoto's size
    (g2cl.sizing.fit_geometry), unless a geometry option was given; logs the choice."""
    if any(given.get(name) is not None for name in GEOMETRY_OPTIONS):
        return preset
    width, height = ortho_ground_size(ortho, nodata)
    geometry = Geometry(preset.size_m, preset.spacing_m, tuple(preset.altitudes_m),
                        preset.jitter_m, preset.buffer_m)
    camera = Camera(preset.hfov_deg, preset.view_size[1] / preset.view_size[0],
                    CutOptions().scale_ratio ** (preset.scales - 1))
    fit = fit_geometry(width, height, geometry, camera, source=ortho)
    log(fit.describe(width, height))
    return with_geometry(preset, fit.geometry) if fit.factor != 1.0 else preset


def fit_training_to_split(data: Path, preset: Preset, given: dict) -> tuple[int, int, str]:
    """(batch size, epochs, why) for the training locations the split left
    (g2cl.sizing.fit_training); a batch size or epochs given as options are kept."""
    from dataclasses import replace

    index = read_index(data, geometry=False, neighbours=False)  # counts only
    tiles = index.tiles
    with_both = set(tiles.loc[tiles["platform"] == "satellite", "location_id"]) & set(
        tiles.loc[tiles["platform"] == "uav", "location_id"])
    train = index.locations[index.locations["split"] == "train"]
    count = int(train["location_id"].isin(with_both).sum())
    advice = (f"use a larger orthophoto, a smaller --buffer (now {preset.buffer_m:g} m) or a "
              f"smaller --test-fraction (now {preset.test_fraction:g})")
    fit = fit_training(count, preset.batch_size, TrainConfig().pairs_per_location, preset.epochs,
                       source=data, advice=advice)
    batch_size, epochs = given.get("batch_size"), given.get("epochs")
    kept = [f"--{name} {value} as given" for name, value in
            (("batch-size", batch_size), ("epochs", epochs)) if value is not None]
    if kept:
        fit = replace(fit, batch_size=batch_size or fit.batch_size, epochs=epochs or fit.epochs)
        why = "; ".join([f"{count} training locations, {fit.steps_per_epoch} steps per epoch", *kept])
    else:
        why = fit.describe(count, preset.batch_size, preset.epochs)
    log(why)
    return fit.batch_size, fit.epochs, why


def add_sizing_report(report: Path, run: Run) -> None:
    """Append how the geometry, the batch and the epochs were chosen to report.md."""
    preset = run.state["settings"]["preset"]
    train = run.state["done"].get("train", {})
    lines = ["", "## Settings fitted to the region (g2cl.sizing)", "",
             f"- geometry: tiles {preset['size_m']:.1f} m every {preset['spacing_m']:.1f} m, views "
             f"from {', '.join(f'{a:g}' for a in preset['altitudes_m'])} m, buffer "
             f"{preset['buffer_m']:.1f} m (the preset's scaled to the orthophoto when no geometry "
             "option is given)",
             f"- training: {train.get('fitted', 'not recorded (a run from before sizing)')}; "
             f"batch {train.get('batch_size', '?')} pairs, {train.get('epochs', '?')} epochs", ""]
    write_text_atomic(report, report.read_text().rstrip("\n") + "\n" + "\n".join(lines))
