"""A region run's settings fitted to its size (g2cl.pipeline.sizing): the ground geometry to the
orthophoto before cutting, the training budget to the map's resolution against the views', the
batch and the epochs to the training locations the split left, and the section of report.md
that says what was chosen and why."""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import replace
from pathlib import Path

from geotiles.cut import CutOptions
from geotiles.errors import InputError
from geotiles.index import read_index
from geotiles.outputs import write_text_atomic

from ..train.config import TrainConfig
from .presets import Preset
from .run import Run, log
from .sizing import Camera, Geometry, fit_geometry, fit_training, with_geometry

# Options that fix the geometry (then it is not fitted) and the training size.
GEOMETRY_OPTIONS = ("size_m", "spacing_m", "altitudes_m", "buffer_m")


def ortho_ground_size(ortho: str | os.PathLike, nodata: float | None) -> tuple[float, float]:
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


def fit_preset_to_region(preset: Preset, ortho: str | os.PathLike, nodata: float | None,
                         given: dict) -> Preset:
    """The preset with its ground geometry scaled to the orthophoto's size
    (g2cl.pipeline.sizing.fit_geometry), unless a geometry option was given; logs the choice."""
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


# The budget for a map much coarser than the views (benchmarks/robust.py, "long64"): a 1.0-1.2 m
# hazy satellite product against 13 cm drone views reached Recall@1 16-22 % at the preset's
# 128 px / 12 epochs, its training loss still falling, and 47-60 % at 64 px / 96 epochs (about
# twice the training time on Banepa: 300-345 s against 135-170 s on 2 idle cores); where both
# sides are alike (views and tiles from one
# source, or NAIP against NAIP) the preset's budget is as good or better (naip-xt 71 % against
# 64 % at 64 px: MobileNetV2's last feature map is 2 x 2 there).
COARSE_MAP_GAP = 1.5  # the map's effective pixel over the views', at the encoder's input
COARSE_IMAGE_SIZE = 64
COARSE_EPOCH_FACTOR = 8
# ... and the sensor-gap randomisation wider and more often there ("wide64"): its ranges at 1.5
# times their reach on 80 % of the satellite tiles. Set from what banepa-hx and banepa-mx go
# past, tested on a pan-sharpened look nobody tuned on (banepa-px, 1.0 m): Recall@1 81.7 %
# against 75.5 % with the randomisation at strength 1 on half the tiles, paired +6.2 +- 0.9
# points over 3 seeds (benchmarks/results/robust.md, gap4).
COARSE_APPEARANCE_STRENGTH = 1.5
COARSE_APPEARANCE_PROBABILITY = 0.8
# ... and each view normalised by its own batch-norm statistics there ("perview64": every weight
# still shared). Set from no look; tested on two looks nobody tuned on, paired by seed against
# wide64 (benchmarks/results/robust.md, gap6 and gap5): Recall@1 +5.8, +2.6 and +12.8 points on
# banepa-wx (81.0 % against 74.0 %), +7.7, +4.4 and +5.1 on banepa-sx (66.3 % against 60.6 %).
COARSE_BATCH_NORM = "per-view"
# ... and a second sensor gap over part of half the randomised tiles there ("mixpv64": in
# smooth patches, or where the ground has a colour). Set from banepa-sx's, -mx's and -px's
# changes across a tile; tested on a look nobody tuned on, paired by seed against perview64
# (benchmarks/results/robust.md, gap7): banepa-ax +4.8, +4.5 and +6.3 points of Recall@1
# (88.4 % against 83.3 %; same-source 93.6 %). The whole coarse budget, judged afterwards on an
# eighth look unseen by every recipe (gap8, banepa-ox): 86.9 %, 6.7 points below same-source.
COARSE_APPEARANCE_MIX = 0.5


def raster_gsd_m(path: str | os.PathLike, nodata: float | None) -> float:
    """A raster's pixel size in ground metres at its centre (geometric mean of its sides)."""
    from pyproj import Transformer

    from geotiles.cut import ground_resolution
    from geotiles.grid import ground_crs
    from geotiles.raster import open_source

    source = open_source(path, nodata)
    with source.open() as dataset:
        x, y = dataset.transform @ (dataset.width / 2, dataset.height / 2)
        lon, lat = Transformer.from_crs(dataset.crs, "EPSG:4326", always_xy=True).transform(x, y)
    return ground_resolution(source, ground_crs(lon, lat))


def resolution_gap(preset: Preset, rasters: Iterable[str | os.PathLike], ortho: str | os.PathLike,
                   nodata: float | None) -> tuple[float, str]:
    """How much coarser the map's tiles reach the encoder than the views: each side's effective
    pixel is the larger of its source's pixel and the encoder's (the smallest tile's ground side
    over the image size; the views' north-up crop has about that side); the gap is the
    coarsest raster's over the views'. Returns (gap, a sentence with the numbers)."""
    encoder_px = preset.size_m / preset.image_size
    view_gsd = raster_gsd_m(ortho, nodata)
    map_gsd = max(raster_gsd_m(path, nodata) for path in rasters)
    gap = max(map_gsd, encoder_px) / max(view_gsd, encoder_px)
    return gap, (f"map pixel {map_gsd:.2f} m, view source pixel {view_gsd:.2f} m, encoder pixel "
                 f"{encoder_px:.2f} m ({preset.size_m:g} m tiles at {preset.image_size} px): "
                 f"the map reaches the encoder {gap:.2f} times coarser than the views")


def fit_budget_to_map(preset: Preset, rasters: Iterable[str | os.PathLike],
                      ortho: str | os.PathLike, nodata: float | None,
                      given: dict) -> tuple[Preset, str]:
    """The preset with COARSE_IMAGE_SIZE px images for COARSE_EPOCH_FACTOR times its epochs, and
    the randomisation at COARSE_APPEARANCE_STRENGTH on COARSE_APPEARANCE_PROBABILITY of the tiles
    (COARSE_APPEARANCE_MIX of those with a second gap) and COARSE_BATCH_NORM statistics, when
    the map is at least COARSE_MAP_GAP times coarser than the views at the encoder
    (:func:`resolution_gap`), unless --image-size or --epochs was given; and why, logged."""
    kept = [f"--{name.replace('_', '-')} given" for name in ("image_size", "epochs")
            if given.get(name) is not None]
    if kept:
        why = f"budget: {' and '.join(kept)}, not fitted to the map's resolution"
    else:
        gap, numbers = resolution_gap(preset, rasters, ortho, nodata)
        if gap >= COARSE_MAP_GAP:
            fitted = replace(preset, image_size=COARSE_IMAGE_SIZE,
                             epochs=preset.epochs * COARSE_EPOCH_FACTOR,
                             appearance_strength=COARSE_APPEARANCE_STRENGTH,
                             appearance_probability=COARSE_APPEARANCE_PROBABILITY,
                             batch_norm=COARSE_BATCH_NORM,
                             appearance_mix=COARSE_APPEARANCE_MIX)
            why = (f"budget: {numbers}, at least {COARSE_MAP_GAP:g}: {fitted.image_size} px "
                   f"images for {fitted.epochs} epochs, the sensor-gap randomisation at strength "
                   f"{fitted.appearance_strength:g} on {fitted.appearance_probability:.0%} of the "
                   f"tiles ({fitted.appearance_mix:.0%} of those with a second gap over part of "
                   f"the tile), each view normalised by its own batch-norm statistics, instead of "
                   f"{preset.image_size} px for {preset.epochs} (strength "
                   f"{preset.appearance_strength:g}, {preset.appearance_probability:.0%}, "
                   f"statistics {preset.batch_norm})")
            log(why)
            return fitted, why
        why = (f"budget: {numbers}, under {COARSE_MAP_GAP:g}: the preset's {preset.image_size} px "
               f"for {preset.epochs} epochs")
    log(why)
    return preset, why


def fit_training_to_split(data: Path, preset: Preset, given: dict) -> tuple[int, int, str]:
    """(batch size, epochs, why) for the training locations the split left
    (g2cl.pipeline.sizing.fit_training); a batch size or epochs given as options are kept."""
    index = read_index(data, geometry=False, neighbours=False)  # counts only
    tiles = index.tiles
    with_both = set(tiles.loc[tiles["platform"] == "satellite", "location_id"]) & set(
        tiles.loc[tiles["platform"] == "uav", "location_id"])
    train = index.locations[index.locations["split"] == "train"]
    count = int(train["location_id"].isin(with_both).sum())
    advice = (f"use a larger orthophoto, a smaller {{buffer_m}} (now {preset.buffer_m:g} m) or a "
              f"smaller {{test_fraction}} (now {preset.test_fraction:g})")
    fit = fit_training(count, preset.batch_size, TrainConfig().pairs_per_location, preset.epochs,
                       source=data, advice=advice,
                       arguments={"buffer_m": "buffer_m", "test_fraction": "test_fraction"})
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
    lines = ["", "## Settings fitted to the region (g2cl.pipeline.sizing)", "",
             f"- geometry: tiles {preset['size_m']:.1f} m every {preset['spacing_m']:.1f} m, views "
             f"from {', '.join(f'{a:g}' for a in preset['altitudes_m'])} m, buffer "
             f"{preset['buffer_m']:.1f} m (the preset's scaled to the orthophoto when no geometry "
             "option is given)",
             f"- {run.state['settings'].get('budget', 'budget: not recorded (a run from before it was fitted)')}"
             f"; images {preset['image_size']} px",
             f"- training: {train.get('fitted', 'not recorded (a run from before sizing)')}; "
             f"batch {train.get('batch_size', '?')} pairs, {train.get('epochs', '?')} epochs", ""]
    write_text_atomic(report, report.read_text().rstrip("\n") + "\n" + "\n".join(lines))
