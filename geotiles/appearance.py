"""Photometric changes that make a rendered UAV view look like a camera took it, not a mosaic.

An orthophoto is a colour-balanced, sharpened mosaic; a UAV photo has its own exposure, white
balance, a little haze and blur, and JPEG artefacts. Each view draws one :class:`Appearance`
from :class:`AppearanceRanges` so that views do not share the satellite's (or each other's)
look. Effects are applied in the order light meets them: haze (atmosphere), blur (optics,
motion), exposure and white balance (sensor), contrast (tone curve), JPEG (encoder).

Images are float RGB arrays in [0, 1] with shape (rows, cols, 3).
"""

from __future__ import annotations

import io
from dataclasses import dataclass, replace

import numpy as np
from PIL import Image
from scipy import ndimage

# Haze adds scattered skylight: a slightly blue-white veil rather than grey.
AIRLIGHT_RGB = np.array([0.85, 0.88, 0.93], dtype=np.float32)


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


def to_uint8(image: np.ndarray) -> np.ndarray:
    return np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)


def encode_jpeg(image: np.ndarray, quality: int) -> bytes:
    """Encode a float or uint8 RGB image; PIL's encoder is deterministic for fixed settings."""
    pixels = image if image.dtype == np.uint8 else to_uint8(image)
    buffer = io.BytesIO()
    # 4:2:0 chroma subsampling as camera JPEGs use; no EXIF so bytes depend only on pixels.
    Image.fromarray(pixels).save(
        buffer, format="JPEG", quality=quality, subsampling="4:2:0", optimize=False
    )
    return buffer.getvalue()


# --- effects of a satellite product (geotiles degrade): each pixel depends only on its own value,
# except the blur, so the image can be processed block by block.

# Rec. 601 luma weights: the grey that a desaturation pulls towards.
LUMA_RGB = np.array([0.299, 0.587, 0.114], dtype=np.float32)


def masked_blur(image: np.ndarray, sigma_px: float, valid: np.ndarray | None = None) -> np.ndarray:
    """Gaussian blur of an (rows, cols, 3) image that averages valid pixels only.

    A plain blur would bleed the black of empty areas into the valid edge; dividing by the
    blurred mask (normalised convolution) keeps the edge's own colours. Where every pixel is
    valid this is ``scipy.ndimage.gaussian_filter`` (truncated at 4 sigma).
    """
    if sigma_px <= 0.0:
        return image
    sigma = (sigma_px, sigma_px, 0.0)
    if valid is None or valid.all():
        return ndimage.gaussian_filter(image, sigma=sigma)
    weight = valid.astype(np.float32)[..., None]
    total = ndimage.gaussian_filter(image * weight, sigma=sigma)
    share = ndimage.gaussian_filter(weight, sigma=sigma)
    return np.where(share > 0, total / np.maximum(share, np.float32(1e-12)), image)


def scale_saturation(image: np.ndarray, saturation: float) -> np.ndarray:
    """Move each pixel away from (> 1) or towards (< 1) its grey (luma); 0 gives grey."""
    luma = (image @ LUMA_RGB)[..., None]
    return luma + np.float32(saturation) * (image - luma)


def white_balance(image: np.ndarray, gains_rgb: tuple[float, float, float]) -> np.ndarray:
    """Per-channel gains: (0.94, 0.98, 1.06) is a cooler balance than the source's."""
    return image * np.asarray(gains_rgb, dtype=np.float32)


def tone_curve(image: np.ndarray, gamma: float, black: float = 0.0, white: float = 1.0) -> np.ndarray:
    """``black + (white - black) * x ** gamma`` on the clipped image: a gamma > 1 darkens the
    mid-tones; a black level above 0 and a white level below 1 are the flat, lifted look of haze
    and of a product stretched for the whole scene rather than for this area."""
    clipped = np.clip(image, 0.0, 1.0)
    curved = clipped if gamma == 1.0 else clipped ** np.float32(gamma)
    return np.float32(black) + np.float32(white - black) * curved


def decode_jpeg(data: bytes) -> np.ndarray:
    """The uint8 RGB pixels of JPEG bytes (the counterpart of :func:`encode_jpeg`)."""
    with Image.open(io.BytesIO(data)) as image:
        return np.asarray(image.convert("RGB")).copy()


# --- sensor gaps: broader randomisation for training (g2cl draws one per image) ----------------
#
# A satellite product differs from a drone mosaic by more than a camera's look: its own colour
# processing per channel, a resolution and resampling chain, product JPEG, atmosphere, sensor
# noise, and shadows of another time of day. Training that sees only one such gap learns that
# one; drawing a new one per image teaches the encoder to ignore the whole family. Each effect
# is a plain function of a float RGB image in [0, 1] so that it can be checked on its own.


def channel_gamma(image: np.ndarray, gammas) -> np.ndarray:
    """Per-channel tone curve x ** gamma on the clipped image (gamma > 1 darkens the mid-tones of
    that channel)."""
    return np.clip(image, 0.0, 1.0) ** np.asarray(gammas, dtype=np.float32)


def hue_rotation(degrees: float) -> np.ndarray:
    """The RGB matrix that turns every colour by ``degrees`` about the grey axis (greys stay):
    applied as ``image @ hue_rotation(d).T``."""
    theta = np.deg2rad(degrees)
    cross = np.array([[0, -1, 1], [1, 0, -1], [-1, 1, 0]], np.float64) / np.sqrt(3.0)
    matrix = np.cos(theta) * np.eye(3) + np.sin(theta) * cross + (1 - np.cos(theta)) / 3.0
    return matrix.astype(np.float32)


def crosstalk_matrix(leaks) -> np.ndarray:
    """The RGB matrix of bands that leak into each other: ``leaks`` are the six off-diagonal
    shares (R<-G, R<-B, G<-R, G<-B, B<-R, B<-G); each row sums to 1, so greys stay grey."""
    matrix = np.zeros((3, 3), np.float32)
    matrix[~np.eye(3, dtype=bool)] = np.asarray(leaks, np.float32)
    matrix[np.eye(3, dtype=bool)] = 1.0 - matrix.sum(axis=1)
    return matrix


def resample(image: np.ndarray, factor: float) -> np.ndarray:
    """Down to ``factor`` (< 1) of the size with an area average, then back up bilinearly: the
    detail a coarser product never had, with the softness of its upsampling."""
    if factor >= 1.0:
        return image
    rows, cols = image.shape[:2]
    small = (max(1, round(cols * factor)), max(1, round(rows * factor)))
    pixels = Image.fromarray(to_uint8(image))
    coarse = pixels.resize(small, Image.Resampling.BOX).resize((cols, rows), Image.Resampling.BILINEAR)
    return np.asarray(coarse, dtype=np.float32) / 255.0


def jpeg_round_trip(image: np.ndarray, quality: int) -> np.ndarray:
    """The image after JPEG encoding at ``quality`` and decoding (blocks, ringing, chroma loss)."""
    return decode_jpeg(encode_jpeg(image, quality)).astype(np.float32) / 255.0


def add_haze(image: np.ndarray, amount: float) -> np.ndarray:
    """Blend ``amount`` of the airlight in (lifts the blacks, lowers the contrast)."""
    return image * np.float32(1.0 - amount) + AIRLIGHT_RGB * np.float32(amount)


def add_noise(image: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Independent Gaussian noise of standard deviation ``sigma`` (in [0, 1] units) per sample."""
    if sigma <= 0.0:
        return image
    return np.clip(image + rng.normal(0.0, sigma, image.shape).astype(np.float32), 0.0, 1.0)


def scale_contrast(image: np.ndarray, factor: float) -> np.ndarray:
    """Contrast about the image's mean level."""
    pivot = image.mean()
    return np.clip((image - pivot) * np.float32(factor) + pivot, 0.0, 1.0)


def cast_shadow(image: np.ndarray, strength: float, angle_deg: float, offset: float) -> np.ndarray:
    """Darken the half of the image beyond a straight edge by ``strength`` (0: none, 1: black):
    the edge runs across the image at ``angle_deg``, ``offset`` (-1..1) of the half-diagonal
    from the centre, softened over a twentieth of the side, as a cloud or building shadow."""
    rows, cols = image.shape[:2]
    y, x = np.mgrid[0:rows, 0:cols].astype(np.float32)
    y, x = (y - (rows - 1) / 2) / max(rows, cols), (x - (cols - 1) / 2) / max(rows, cols)
    angle = np.deg2rad(angle_deg)
    signed = x * np.cos(angle) + y * np.sin(angle) - offset * 0.5 * np.sqrt(2.0)
    inside = 1.0 / (1.0 + np.exp(-signed / 0.05 * 4.0))  # 0 .. 1 across the soft edge
    return image * (1.0 - np.float32(strength) * inside[..., None])


def colour_transfer(image: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Per-channel mean and standard deviation of ``reference`` given to ``image`` (Reinhard's
    transfer, in RGB): another epoch's or sensor's colours on this image's ground."""
    mean, std = image.mean(axis=(0, 1)), image.std(axis=(0, 1))
    target_mean, target_std = reference.mean(axis=(0, 1)), reference.std(axis=(0, 1))
    scale = np.where(std > 1e-6, target_std / np.maximum(std, 1e-6), 1.0)
    return np.clip((image - mean) * scale + target_mean, 0.0, 1.0).astype(np.float32)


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


def smooth_field(rng: np.random.Generator, rows: int, cols: int, cell_px: float) -> np.ndarray:
    """Smooth random relief (rows, cols), about zero-mean and unit-spread: unit Gaussian noise on
    a grid of ``cell_px`` cells, spread bicubically."""
    cells = (max(1, int(rows / cell_px)) + 2, max(1, int(cols / cell_px)) + 2)
    grid = rng.normal(size=cells).astype(np.float32)
    # The grid's outer cells lie beyond the image: the field has no edge of its own there.
    big = Image.fromarray(grid).resize((int(round(cells[1] * cell_px)), int(round(cells[0] * cell_px))),
                                       Image.Resampling.BICUBIC)
    field = np.asarray(big, np.float32)
    top, left = (field.shape[0] - rows) // 2, (field.shape[1] - cols) // 2
    return field[top:top + rows, left:left + cols]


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
