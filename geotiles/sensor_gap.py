"""Sensor gaps: broader randomisation for training (g2cl draws one per image).

A satellite product differs from a drone mosaic by more than a camera's look: its own colour
processing per channel, a resolution and resampling chain, product JPEG, atmosphere, sensor
noise, and shadows of another time of day. Training that sees only one such gap learns that
one; drawing a new one per image teaches the encoder to ignore the whole family. A gap is drawn
(:func:`draw_sensor_gap`) from :class:`SensorGapRanges` and applied (:func:`apply_sensor_gap`)
as a chain of the effects of :mod:`geotiles.image_effects`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .image_effects import (
    add_haze,
    add_noise,
    cast_shadow,
    channel_gamma,
    colour_transfer,
    crosstalk_matrix,
    hue_rotation,
    jpeg_round_trip,
    masked_blur,
    resample,
    scale_contrast,
    scale_saturation,
    smooth_field,
    white_balance,
)


@dataclass(frozen=True)
class SensorGap:
    """One draw of every effect; the neutral values leave an image as it is."""

    gammas: tuple[float, float, float] = (1.0, 1.0, 1.0)
    gains: tuple[float, float, float] = (1.0, 1.0, 1.0)
    blur_sigma_px: float = 0.0
    resample_factor: float = 1.0
    haze: float = 0.0
    contrast: float = 1.0
    shadow_strength: float = 0.0
    shadow_angle_deg: float = 0.0
    shadow_offset: float = 0.0
    noise_sigma: float = 0.0
    jpeg_quality: int = 100  # 100: no JPEG round trip
    transfer: bool = False  # take the colours of a reference image first
    # Another sensor's bands and colour processing (drawn only where SensorGapRanges asks):
    crosstalk: tuple[float, ...] = (0.0,) * 6  # crosstalk_matrix's off-diagonal shares
    hue_deg: float = 0.0
    saturation: float = 1.0
    # A second gap over part of the image (drawn only where SensorGapRanges asks): its light and
    # colour (not its noise or JPEG, which stay the product's) where ``mix_mask`` says.
    second: SensorGap | None = None
    mix_cell: float = 0.0  # > 0: patches of this share of the side; 0: keyed to ground colour
    mix_hue_deg: float = 0.0  # ground colour: the direction in the opponent-colour plane
    mix_cover: float = 0.5  # the share of the image the second gap covers, about


@dataclass(frozen=True)
class SensorGapRanges:
    """How far each effect goes, and how often, at strength 1. Chosen from what separates
    products, not from any benchmark's degradation:

    - gamma 0.75..1.35 per channel and gains 0.85..1.15 per channel: the spread of colour
      processing between satellite products, seasons and drone cameras;
    - blur sigma 0..1.5 px and resampling to 0.4..1 of the size (half the time): from a sharp
      mosaic to a product 2.5 times coarser;
    - haze 0..0.25, contrast 0.7..1.3;
    - a shadow edge darkening one side by 0..0.5, a third of the time;
    - noise sigma 0..0.03 (8 of 255);
    - JPEG quality 30..95, half the time; colour transfer from another image, a quarter;
    - with chance ``colour_chance`` (0 unless asked: g2cl's ``appearance_colour``), another
      sensor's bands and colour processing: each band leaking 0..6 % into each other one, the
      hue turned by -12..12 degrees, saturation 0.7..1.3;
    - with chance ``mix_chance`` (0 unless asked: g2cl's ``appearance_mix``), a change that is
      not the same across the image: a second gap, drawn from the same ranges, over part of it
      (``mix_mask``): in smooth patches of 0.15..0.6 of the side (cloud shadow and veil, a
      mosaic's seams, uneven light), or, a third of the time, where the ground has a colour (a
      random direction in the opponent-colour plane: vegetation in another season, wet soil,
      roofs of another sensor's rendering); covering 0.2..0.8 of the image.
    """

    gamma: tuple[float, float] = (0.75, 1.35)
    gain: tuple[float, float] = (0.85, 1.15)
    blur_sigma_px: tuple[float, float] = (0.0, 1.5)
    resample_factor: tuple[float, float] = (0.4, 1.0)
    resample_chance: float = 0.5
    haze: tuple[float, float] = (0.0, 0.25)
    contrast: tuple[float, float] = (0.7, 1.3)
    shadow_strength: tuple[float, float] = (0.0, 0.5)
    shadow_chance: float = 1 / 3
    noise_sigma: tuple[float, float] = (0.0, 0.03)
    jpeg_quality: tuple[int, int] = (30, 95)
    jpeg_chance: float = 0.5
    transfer_chance: float = 0.25
    crosstalk: tuple[float, float] = (0.0, 0.06)
    hue_deg: tuple[float, float] = (-12.0, 12.0)
    saturation: tuple[float, float] = (0.7, 1.3)
    colour_chance: float = 0.0
    mix_chance: float = 0.0
    mix_cell: tuple[float, float] = (0.15, 0.6)
    mix_cover: tuple[float, float] = (0.2, 0.8)
    mix_keyed_chance: float = 1 / 3

    def scaled(self, strength: float) -> SensorGapRanges:
        """Every range's distance from neutral times ``strength`` (0: nothing changes)."""
        def around(bounds, neutral):
            return tuple(neutral + strength * (b - neutral) for b in bounds)

        return SensorGapRanges(
            gamma=around(self.gamma, 1.0), gain=around(self.gain, 1.0),
            blur_sigma_px=around(self.blur_sigma_px, 0.0),
            resample_factor=around(self.resample_factor, 1.0), resample_chance=self.resample_chance,
            haze=around(self.haze, 0.0), contrast=around(self.contrast, 1.0),
            shadow_strength=around(self.shadow_strength, 0.0), shadow_chance=self.shadow_chance,
            noise_sigma=around(self.noise_sigma, 0.0),
            jpeg_quality=tuple(int(round(q)) for q in around(self.jpeg_quality, 100)),
            jpeg_chance=self.jpeg_chance if strength > 0 else 0.0,
            transfer_chance=self.transfer_chance if strength > 0 else 0.0,
            crosstalk=around(self.crosstalk, 0.0), hue_deg=around(self.hue_deg, 0.0),
            saturation=around(self.saturation, 1.0),
            colour_chance=self.colour_chance if strength > 0 else 0.0,
            mix_chance=self.mix_chance if strength > 0 else 0.0, mix_cell=self.mix_cell,
            mix_cover=self.mix_cover, mix_keyed_chance=self.mix_keyed_chance)


def draw_sensor_gap(rng: np.random.Generator, ranges: SensorGapRanges) -> SensorGap:
    """One gap, drawn in a fixed order (a seeded generator always gives the same; the colour
    draws, then the mix's, come last, and only when their chance is > 0, so that ranges without
    them draw what they always drew)."""
    gammas = tuple(float(g) for g in rng.uniform(*ranges.gamma, size=3))
    gains = tuple(float(g) for g in rng.uniform(*ranges.gain, size=3))
    blur = float(rng.uniform(*ranges.blur_sigma_px))
    factor = float(rng.uniform(*ranges.resample_factor))
    factor = factor if rng.random() < ranges.resample_chance else 1.0
    haze = float(rng.uniform(*ranges.haze))
    contrast = float(rng.uniform(*ranges.contrast))
    shadow = float(rng.uniform(*ranges.shadow_strength))
    shadow = shadow if rng.random() < ranges.shadow_chance else 0.0
    angle, offset = float(rng.uniform(0.0, 360.0)), float(rng.uniform(-0.8, 0.8))
    noise = float(rng.uniform(*ranges.noise_sigma))
    quality = int(rng.integers(ranges.jpeg_quality[0], ranges.jpeg_quality[1] + 1))
    quality = quality if rng.random() < ranges.jpeg_chance else 100
    transfer = bool(rng.random() < ranges.transfer_chance)
    colour = {}
    if ranges.colour_chance > 0 and rng.random() < ranges.colour_chance:
        colour = dict(crosstalk=tuple(float(c) for c in rng.uniform(*ranges.crosstalk, size=6)),
                      hue_deg=float(rng.uniform(*ranges.hue_deg)),
                      saturation=float(rng.uniform(*ranges.saturation)))
    mix = {}
    if ranges.mix_chance > 0 and rng.random() < ranges.mix_chance:
        keyed = bool(rng.random() < ranges.mix_keyed_chance)
        mix = dict(mix_cell=0.0 if keyed else float(rng.uniform(*ranges.mix_cell)),
                   mix_hue_deg=float(rng.uniform(0.0, 360.0)),
                   mix_cover=float(rng.uniform(*ranges.mix_cover)),
                   second=draw_sensor_gap(rng, replace(ranges, mix_chance=0.0)))
    return SensorGap(gammas, gains, blur, factor, haze, contrast, shadow, angle, offset, noise,
                     quality, transfer, **colour, **mix)


def mix_mask(image: np.ndarray, gap: SensorGap, rng: np.random.Generator) -> np.ndarray:
    """Where ``gap.second`` applies, in [0, 1] (rows, cols, 1): about ``gap.mix_cover`` of the
    pixels past a soft edge. Patches (``mix_cell`` > 0): a smooth random field of cells that
    share of the side. Keyed to ground colour (``mix_cell`` 0): the pixels' opponent colour
    (red - green, yellow - blue) along the direction ``mix_hue_deg``, lightly smoothed."""
    rows, cols = image.shape[:2]
    if gap.mix_cell > 0:
        key = smooth_field(rng, rows, cols, gap.mix_cell * max(rows, cols))
    else:
        red_green = image[..., 0] - image[..., 1]
        yellow_blue = 0.5 * (image[..., 0] + image[..., 1]) - image[..., 2]
        angle = np.deg2rad(gap.mix_hue_deg)
        key = masked_blur((np.cos(angle) * red_green + np.sin(angle) * yellow_blue)[..., None], 1.0)[..., 0]
    level = np.quantile(key, 1.0 - gap.mix_cover)
    spread = max(float(key.std()), 1e-6)
    return np.clip((key - level) / spread + 0.5, 0.0, 1.0).astype(np.float32)[..., None]


def apply_sensor_gap(image: np.ndarray, gap: SensorGap, rng: np.random.Generator,
                     reference: np.ndarray | None = None) -> np.ndarray:
    """A new float image in [0, 1]: colour transfer (when drawn and a ``reference`` is given),
    then in the order light meets them: shadow (ground), haze (atmosphere), blur and resampling
    (optics, product resolution), band cross-talk and hue (the sensor's bands), gains, gamma and
    saturation (colour processing), contrast; where a second gap is drawn, its own such changes
    blended in over its mask (:func:`mix_mask`); then noise (sensor) and JPEG (product). ``rng``
    draws the noise and the mask's patches."""
    image = image.astype(np.float32)  # the changes make new arrays: both gaps may share it
    out = _light_and_colour(image, gap, reference)
    if gap.second is not None:
        mask = mix_mask(image, gap, rng)
        out = out * (1.0 - mask) + _light_and_colour(image, gap.second, reference) * mask
    out = add_noise(out, gap.noise_sigma, rng)
    if gap.jpeg_quality < 100:
        out = jpeg_round_trip(out, gap.jpeg_quality)
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def _light_and_colour(out: np.ndarray, gap: SensorGap, reference: np.ndarray | None) -> np.ndarray:
    """apply_sensor_gap's changes before the sensor's noise and the product's JPEG."""
    if gap.transfer and reference is not None:
        out = colour_transfer(out, reference.astype(np.float32))
    if gap.shadow_strength > 0.0:
        out = cast_shadow(out, gap.shadow_strength, gap.shadow_angle_deg, gap.shadow_offset)
    out = add_haze(out, gap.haze)
    out = masked_blur(out, gap.blur_sigma_px)
    out = resample(out, gap.resample_factor)
    if any(gap.crosstalk) or gap.hue_deg:
        bands = hue_rotation(gap.hue_deg) @ crosstalk_matrix(gap.crosstalk)
        out = np.clip(out @ bands.T, 0.0, 1.0)
    out = channel_gamma(white_balance(out, gap.gains), gap.gammas)
    if gap.saturation != 1.0:
        out = np.clip(scale_saturation(out, gap.saturation), 0.0, 1.0)
    return scale_contrast(out, gap.contrast)
