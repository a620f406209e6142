"""The settings of a region run: the presets (each field with its help, unit and range, the
source of the pipeline's options), the camera taken from real photos, the survey of
``--flights``, and the cut and simulation settings a preset makes."""

from __future__ import annotations

import os
import statistics
from dataclasses import dataclass

from geotiles.cut import CutOptions
from geotiles.errors import InputError
from geotiles.flight import FlightConfig
from geotiles.limits import (
    MAX_ALTITUDE_M,
    MAX_GROUND_M,
    MAX_IMAGE_SIZE,
    MAX_SCALES,
    MAX_SEED,
    MAX_TILE_PX,
    MAX_VIEW_PX,
    MAX_VIEWS_PER_ALTITUDE,
)
from geotiles.settings import check_settings, setting, specs
from geotiles.simulate import MAX_JITTER_M, SimulateConfig

from ..model.card import BATCH_NORM
from ..train.config import MAX_BATCH_PAIRS, MAX_EPOCHS, TrainConfig


@dataclass(frozen=True)
class Preset:
    """Everything the chain needs besides the inputs; `--quick` and the default are two of them.
    Constructing one checks every field (:func:`geotiles.settings.check_settings`).

    Geometry: a nadir view from altitude A with a 72 deg horizontal field of view on a 4:3 frame
    is 1.45 A x 1.09 A on the ground; turned north-up it keeps the central square of side
    1.09 A / sqrt 2 = 0.77 A (62 m at 80 m, 77 m at 100 m), which the 62 m and 74 m satellite
    scales match.
    """

    size_m: float = setting(62.0, "Ground footprint of the smallest tile.", unit="m", low=0,
                            low_open=True, high=specs(CutOptions)["size_m"].high, flag="--size")
    spacing_m: float = setting(20.0, "Distance between locations.", unit="m", low=0,
                               low_open=True, high=MAX_GROUND_M, flag="--spacing")
    scales: int = setting(2, "Tile scales.", low=1, high=MAX_SCALES)
    tile_px: int = setting(160, "Satellite tile side.", unit="px", low=8, high=MAX_TILE_PX)
    altitudes_m: tuple[float, ...] = setting((80.0, 90.0, 100.0), "UAV altitudes, e.g. 80,90,100.",
                                             unit="m", low=0, low_open=True, high=MAX_ALTITUDE_M,
                                             flag="--altitudes")
    views_per_altitude: int = setting(1, "Simulated views of each location at each altitude.",
                                      low=1, high=MAX_VIEWS_PER_ALTITUDE, option=False)
    view_size: tuple[int, ...] = setting((256, 192), "Simulated view size, width and height.",
                                         unit="px", low=8, high=MAX_VIEW_PX, option=False)
    hfov_deg: float = setting(72.0, "UAV camera horizontal field of view.", unit="deg", low=0,
                              high=180, low_open=True, high_open=True, flag="--hfov")
    # A UAV is never exactly above a grid point: views are taken up to 5 m off it, so the error
    # in metres measures the position, not the distance between grid points.
    jitter_m: float = setting(5.0, "Largest offset of a view from its location.", unit="m",
                              low=0, high=MAX_JITTER_M, option=False)
    # Point-cloud orthophotos have holes.
    max_invalid: float = setting(0.01, "Largest share of a kept tile or view that is off the "
                                 "data.", low=0, high=1, aliases=("--max-nodata",))
    neighbours_k: int = setting(8, "Neighbours per location for the geographic loss.", low=1,
                                high=1024, option=False)
    test_fraction: float = setting(0.3, "Share of locations in test blocks.", low=0, high=1,
                                   low_open=True, high_open=True)
    buffer_m: float = setting(40.0, "Metres around test locations left out of training.",
                              unit="m", low=0, high=MAX_GROUND_M, flag="--buffer")
    epochs: int = setting(12, "Training epochs.", low=1, high=MAX_EPOCHS)
    batch_size: int = setting(64, "Pairs per training batch.", low=1, high=MAX_BATCH_PAIRS)
    image_size: int = setting(128, "Encoder input side.", unit="px", low=16, high=MAX_IMAGE_SIZE)
    lr: float = setting(3e-4, "Peak learning rate.", low=0, low_open=True, high=1, option=False)
    seed: int = setting(0, "Random seed of the views, the split and the training.", low=0,
                        high=MAX_SEED, option=False)
    # The sensor-gap randomisation of the satellite tiles, TrainConfig's unless the map is coarse
    # (g2cl.pipeline.fitting.fit_budget_to_map widens it there).
    appearance_strength: float = setting(TrainConfig.appearance_strength, "Strength of the "
                                         "sensor-gap randomisation.", low=0, high=2, option=False)
    appearance_probability: float = setting(TrainConfig.appearance_probability, "Its chance per "
                                            "tile.", low=0, high=1, option=False)
    # Whether the two views share the backbone's batch-norm statistics (TrainConfig.batch_norm):
    # shared unless the map is coarse (fit_budget_to_map keeps them per view there).
    batch_norm: str = setting(TrainConfig.batch_norm, "Batch-norm statistics of the two views.",
                              choices=BATCH_NORM, option=False)
    # The share of randomised tiles given a second sensor gap over part of them
    # (TrainConfig.appearance_mix): none unless the map is coarse.
    appearance_mix: float = setting(TrainConfig.appearance_mix, "Share of randomised tiles with "
                                    "a second gap.", low=0, high=1, option=False)

    def __post_init__(self) -> None:
        check_settings(self)
        if len(self.view_size) != 2:
            raise InputError(None, f"view_size must be (width, height), not {self.view_size}")


PRESETS = {
    # Banepa 13 cm (~540 locations) on 2 CPU cores in about 15 minutes.
    "default": Preset(),
    # The embedded sample in a few minutes.
    "quick": Preset(tile_px=128, altitudes_m=(80.0, 100.0), views_per_altitude=2, view_size=(192, 144),
                    epochs=6, batch_size=32, image_size=96),
}
# --flights: three legs one grid spacing apart, LEG_SPACINGS spacings long. The default's 4 (80 m
# on the 20 m grid) is benchmarks/bench_track.py's banepa-xp survey; the sample's test blocks are
# too small for it (no placement in 200 tries at 90 m), 3 spacings fit.
LEG_SPACINGS = {"default": 4, "quick": 3}
MAX_FLIGHTS = 100  # ~30 frames each: a few minutes of rendering and tracking on 2 cores


def flight_config(preset: Preset, flights: int, leg_spacings: int) -> FlightConfig:
    """The surveys of --flights: lawnmowers over the test split at the middle of the preset's
    altitudes, with its camera (field of view, frame size, largest invalid share) and seed;
    speed, frame interval, altitude noise, crab and tilt are geotiles.flight's defaults
    (5 m/s every 2 s: frames 10 m apart)."""
    return FlightConfig(pattern="lawnmower", flights=flights, legs=3,
                        leg_length_m=leg_spacings * preset.spacing_m, leg_spacing_m=preset.spacing_m,
                        altitude_m=float(statistics.median(preset.altitudes_m)),
                        width_px=preset.view_size[0], height_px=preset.view_size[1],
                        hfov_deg=preset.hfov_deg, max_invalid=preset.max_invalid,
                        split="test", seed=preset.seed)


def cut_options(preset: Preset, nodata: float | None) -> CutOptions:
    return CutOptions(scales=preset.scales, spacing_m=preset.spacing_m, size_m=preset.size_m,
                      tile_px=preset.tile_px, nodata=nodata, max_invalid=preset.max_invalid)


def simulate_config(preset: Preset) -> SimulateConfig:
    return SimulateConfig(altitudes_m=preset.altitudes_m, views_per_altitude=preset.views_per_altitude,
                          width_px=preset.view_size[0], height_px=preset.view_size[1],
                          hfov_deg=preset.hfov_deg, jitter_m=preset.jitter_m,
                          max_invalid=preset.max_invalid, seed=preset.seed)


def photo_camera(photo_dir: str | os.PathLike, view_width_px: int) -> dict:
    """The simulated camera that matches the real photos: ``hfov_deg`` from their 35 mm
    equivalent focal length and ``view_size`` of ``view_width_px`` with their aspect (medians
    over the photos; {} for what no photo says), so that training views look like the photos.
    Their lens and frame are the camera's own record: photos without GPS give them alike."""
    import numpy as np

    from geotiles.photos import find_photos, read_pose

    poses = [read_pose(path, require_gps=False) for path in find_photos(photo_dir)]
    camera = {}
    fovs = [fov for fov in (pose.horizontal_fov_deg() for pose in poses) if fov is not None]
    if fovs:
        camera["hfov_deg"] = float(np.median(fovs))
    aspect = float(np.median([pose.height_px / pose.width_px for pose in poses]))
    camera["view_size"] = (view_width_px, max(8, round(view_width_px * aspect)))
    return camera


# The Preset fields a region run's options may set (view_size through --view-px WxH).
OVERRIDABLE = (*(name for name, spec in specs(Preset).items() if spec.option), "view_size")


