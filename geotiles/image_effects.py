"""Image effects, each a plain function of a float RGB image (rows, cols, 3) in [0, 1], so that
it can be checked on its own: the camera's look of a simulated view (:mod:`geotiles.appearance`),
a satellite product's (``geotiles degrade``) and the sensor gaps of training
(:mod:`geotiles.sensor_gap`) are made of them.

Effects of a satellite product: each pixel depends only on its own value, except the blur, so
the image can be processed block by block.
"""

from __future__ import annotations

import io

import numpy as np
from numpy.typing import ArrayLike
from PIL import Image
from scipy import ndimage

# Haze adds scattered skylight: a slightly blue-white veil rather than grey.
AIRLIGHT_RGB = np.array([0.85, 0.88, 0.93], dtype=np.float32)


def to_uint8(image: np.ndarray) -> np.ndarray:
    """A float image in [0, 1] as uint8 (rounded, clipped)."""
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




def channel_gamma(image: np.ndarray, gammas: ArrayLike) -> np.ndarray:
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


def crosstalk_matrix(leaks: ArrayLike) -> np.ndarray:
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

