"""Photometric changes that make a rendered UAV view look like a camera took it, not a mosaic.

An orthophoto is a colour-balanced, sharpened mosaic; a UAV photo has its own exposure, white
balance, a little haze and blur, and JPEG artefacts. Each view draws one :class:`Appearance`
from :class:`AppearanceRanges` so that views do not share the satellite's (or each other's)
look. Effects are applied in the order light meets them: haze (atmosphere), blur (optics,
motion), exposure and white balance (sensor), contrast (tone curve), JPEG (encoder).

Images are float RGB arrays in [0, 1] with shape (rows, cols, 3). The effects themselves are in
:mod:`geotiles.image_effects`, the broader sensor gaps of training in :mod:`geotiles.sensor_gap`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import ndimage

from .image_effects import AIRLIGHT_RGB, to_uint8
from .sensor_gap import SensorGapRanges, apply_sensor_gap, draw_sensor_gap
from .settings import setting

# Names that lived here first: g2cl imports them from here.
__all__ = [
    "Appearance", "AppearanceRanges", "SensorGapRanges", "apply_appearance", "apply_sensor_gap",
    "appearance_setting", "draw_appearance", "draw_sensor_gap", "to_uint8",
]


@dataclass(frozen=True)
class Appearance:
    exposure_stops: float = 0.0  # gain 2**stops
    contrast: float = 1.0  # slope of the tone curve around the image's mean level
    temperature: float = 0.0  # > 0 warmer: red gain 1 + t, blue gain 1 - t
    haze: float = 0.0  # share of airlight blended in
    blur_sigma_px: float = 0.0
    jpeg_quality: int = 95


@dataclass(frozen=True)
class AppearanceRanges:
    """Uniform (low, high) ranges of each effect. Defaults and why:

    - exposure +-0.5 stop: auto-exposure over changing ground (roofs vs fields) swings about that.
    - contrast 0.85..1.15: the spread between flat and punchy in-camera colour profiles.
    - temperature +-0.08: red/blue gains of +-8 %, about the step between cloudy and sunny
      white balance presets.
    - haze 0..0.15: light haze at 80-100 m; more would wash out what the satellite still sees.
    - blur 0..1.0 px (Gaussian sigma at the view's size): mild defocus or motion.
    - JPEG quality 75..95: video frames and "normal" stills down to DJI's "fine" setting.
    """

    exposure_stops: tuple[float, float] = (-0.5, 0.5)
    contrast: tuple[float, float] = (0.85, 1.15)
    temperature: tuple[float, float] = (-0.08, 0.08)
    haze: tuple[float, float] = (0.0, 0.15)
    blur_sigma_px: tuple[float, float] = (0.0, 1.0)
    jpeg_quality: tuple[int, int] = (75, 95)

    def __post_init__(self):
        for name, (low, high) in vars(self).items():
            if low > high:
                raise ValueError(f"appearance range {name} has low {low} > high {high}")
        if not (0.0 <= self.haze[0] and self.haze[1] <= 1.0):
            raise ValueError(f"haze must lie in [0, 1], got {self.haze}")
        if self.blur_sigma_px[0] < 0.0:
            raise ValueError(f"blur sigma must be >= 0, got {self.blur_sigma_px}")
        if not (1 <= self.jpeg_quality[0] and self.jpeg_quality[1] <= 100):
            raise ValueError(f"JPEG quality must lie in [1, 100], got {self.jpeg_quality}")


def appearance_setting(drawn_per: str) -> Any:
    """The ``appearance`` field of a settings dataclass whose views draw their look from
    :class:`AppearanceRanges` (defaults unless given), one draw per ``drawn_per``."""
    return setting(help=f"Ranges of the camera's look, drawn per {drawn_per}.",
                   default_factory=AppearanceRanges, option=False)


def draw_appearance(rng: np.random.Generator, ranges: AppearanceRanges) -> Appearance:
    """One appearance, drawn in a fixed order so that a seeded generator always gives the same."""
    return Appearance(
        exposure_stops=float(rng.uniform(*ranges.exposure_stops)),
        contrast=float(rng.uniform(*ranges.contrast)),
        temperature=float(rng.uniform(*ranges.temperature)),
        haze=float(rng.uniform(*ranges.haze)),
        blur_sigma_px=float(rng.uniform(*ranges.blur_sigma_px)),
        jpeg_quality=int(rng.integers(ranges.jpeg_quality[0], ranges.jpeg_quality[1] + 1)),
    )


def apply_appearance(image: np.ndarray, appearance: Appearance) -> np.ndarray:
    """Return a new float image in [0, 1]; JPEG quality is applied by :func:`encode_jpeg`."""
    haze = np.float32(appearance.haze)
    out = image * (1 - haze) + AIRLIGHT_RGB * haze
    if appearance.blur_sigma_px > 0.0:
        out = ndimage.gaussian_filter(out, sigma=(appearance.blur_sigma_px,) * 2 + (0.0,))
    t = appearance.temperature
    gains = np.array([1.0 + t, 1.0, 1.0 - t], dtype=np.float32) * np.float32(2.0**appearance.exposure_stops)
    out = out * gains
    pivot = out.mean()
    out = (out - pivot) * np.float32(appearance.contrast) + pivot
    return np.clip(out, 0.0, 1.0)

