"""The settings of a region run: the presets, the camera taken from real photos, the survey of
``--flights``, and the check that refuses what cannot work before anything is made."""

from __future__ import annotations

import statistics
from dataclasses import dataclass

from geotiles.cut import CutOptions
from geotiles.errors import InputError
from geotiles.flight import FlightConfig
from geotiles.simulate import SimulateConfig

from ..train.config import TrainConfig


@dataclass(frozen=True)
class Preset:
    """Everything the chain needs besides the inputs; `--quick` and the default are two of them.

    Geometry: a nadir view from altitude A with a 72 deg horizontal field of view on a 4:3 frame
    is 1.45 A x 1.09 A on the ground; turned north-up it keeps the central square of side
    1.09 A / sqrt 2 = 0.77 A (62 m at 80 m, 77 m at 100 m), which the 62 m and 74 m satellite
    scales match.
    """

    size_m: float = 62.0
    spacing_m: float = 20.0
    scales: int = 2
    tile_px: int = 160
    altitudes_m: tuple[float, ...] = (80.0, 90.0, 100.0)
    views_per_altitude: int = 1
    view_size: tuple[int, int] = (256, 192)
    hfov_deg: float = 72.0
    # A UAV is never exactly above a grid point: views are taken up to 5 m off it, so the error
    # in metres measures the position, not the distance between grid points.
    jitter_m: float = 5.0
    # Largest invalid share of a kept tile or view (point-cloud orthophotos have holes).
    max_nodata: float = 0.01
    neighbours_k: int = 8
    test_fraction: float = 0.3
    buffer_m: float = 40.0
    epochs: int = 12
    batch_size: int = 64
    image_size: int = 128
    lr: float = 3e-4
    seed: int = 0
    # The sensor-gap randomisation of the satellite tiles, TrainConfig's unless the map is coarse
    # (g2cl.pipeline.fitting.fit_budget_to_map widens it there).
    appearance_strength: float = TrainConfig.appearance_strength
    appearance_probability: float = TrainConfig.appearance_probability
    # Whether the two views share the backbone's batch-norm statistics (TrainConfig.batch_norm):
    # shared unless the map is coarse (fit_budget_to_map keeps them per view there).
    batch_norm: str = TrainConfig.batch_norm
    # The share of randomised tiles given a second sensor gap over part of them
    # (TrainConfig.appearance_mix): none unless the map is coarse.
    appearance_mix: float = TrainConfig.appearance_mix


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
                        hfov_deg=preset.hfov_deg, max_invalid=preset.max_nodata,
                        split="test", seed=preset.seed)


def cut_options(preset: Preset, nodata: float | None) -> CutOptions:
    return CutOptions(scales=preset.scales, spacing_m=preset.spacing_m, size_m=preset.size_m,
                      tile_px=preset.tile_px, nodata=nodata, max_invalid=preset.max_nodata)


def simulate_config(preset: Preset) -> SimulateConfig:
    return SimulateConfig(altitudes_m=preset.altitudes_m, views_per_altitude=preset.views_per_altitude,
                          width_px=preset.view_size[0], height_px=preset.view_size[1],
                          hfov_deg=preset.hfov_deg, jitter_m=preset.jitter_m,
                          max_invalid=preset.max_nodata, seed=preset.seed)


def check_preset(preset: Preset, nodata: float | None) -> None:
    """Refuse settings that cannot work before any folder is made."""
    try:
        cut_options(preset, nodata)
        simulate_config(preset)
    except InputError as exc:
        raise InputError(None, f"bad setting: {exc.problem}") from None
    if not 0 < preset.test_fraction < 1 or not preset.buffer_m >= 0:
        raise InputError(None, "bad setting: --test-fraction lies in (0, 1) and --buffer is >= 0")


def photo_camera(photo_dir, view_width_px: int) -> dict:
    """The simulated camera that matches the real photos: ``hfov_deg`` from their 35 mm
    equivalent focal length and ``view_size`` of ``view_width_px`` with their aspect (medians
    over the photos; {} for what no photo says), so that training views look like the photos."""
    import numpy as np

    from geotiles.photos import find_photos, read_pose

    poses = [read_pose(path) for path in find_photos(photo_dir)]
    camera = {}
    fovs = [fov for fov in (pose.horizontal_fov_deg() for pose in poses) if fov is not None]
    if fovs:
        camera["hfov_deg"] = float(np.median(fovs))
    aspect = float(np.median([pose.height_px / pose.width_px for pose in poses]))
    camera["view_size"] = (view_width_px, max(8, round(view_width_px * aspect)))
    return camera


# The Preset fields a region run's options may set.
OVERRIDABLE = ("size_m", "spacing_m", "scales", "tile_px", "altitudes_m", "hfov_deg", "view_size",
               "epochs", "batch_size", "image_size", "max_nodata", "buffer_m", "test_fraction")


