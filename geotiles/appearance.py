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
from dataclasses import dataclass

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
