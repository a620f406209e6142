"""The unseen satellite looks of the robustness study (benchmarks/robust.py): each turns a
neutral, coarser version of the 13 cm Banepa orthophoto into another product.

Each look was fixed, and written down, before any run on it, and is not to be changed after
seeing a result (the study's record: ``benchmarks/results/robust_notes.md``). A look is a
function ``(rgb, rng, jpeg_quality[, valid[, gsd_m]]) -> rgb`` on uint8 RGB images; a
:class:`Look` names one with the GSD, shift, JPEG quality and seed of its raster, and
``benchmarks/regions.py`` gives each its region.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geotiles.image_effects import decode_jpeg, encode_jpeg, hue_rotation


def unseen_look(rgb: np.ndarray, rng: np.random.Generator, jpeg_quality: int) -> np.ndarray:
    """A satellite product look that no augmentation here draws (uint8 RGB -> uint8 RGB):
    channel cross-talk (a colour matrix, not per-channel gains), a warm cast, an S-shaped tone
    curve, an unsharp mask (sharpening halos), noise on luminance only, then JPEG."""
    from PIL import Image, ImageFilter

    x = rgb.astype(np.float32) / 255.0
    mix = np.array([[0.82, 0.15, 0.03], [0.08, 0.80, 0.12], [0.02, 0.22, 0.76]], np.float32)
    x = np.clip(x @ mix.T * np.array([1.10, 1.0, 0.86], np.float32), 0, 1)
    x = x + 0.6 * (x * x * (3 - 2 * x) - x)  # towards smoothstep: an S-curve
    sharpened = Image.fromarray((np.clip(x, 0, 1) * 255).astype(np.uint8)).filter(
        ImageFilter.UnsharpMask(radius=2, percent=90, threshold=2))
    x = np.asarray(sharpened, np.float32)
    x = x + rng.normal(0, 5.0, x.shape[:2]).astype(np.float32)[..., None]
    return decode_jpeg(encode_jpeg(np.clip(x, 0, 255).astype(np.uint8), jpeg_quality))


# gap2's look, fixed before any run of it (see results/robust_notes.md); never tuned on a result.
HARSH_MIX = np.array([[0.70, 0.20, 0.10], [0.15, 0.70, 0.15], [0.05, 0.25, 0.70]], np.float32)
HARSH_SATURATION, HARSH_GAINS, HARSH_HAZE = 0.55, (0.84, 1.04, 1.20), 0.35
HARSH_AIRLIGHT = np.array([0.72, 0.76, 0.82], np.float32)
HARSH_BLUR_PX, HARSH_NOISE = 1.2, 6.0


def harsh_look(rgb: np.ndarray, rng: np.random.Generator, jpeg_quality: int,
               valid: np.ndarray | None = None) -> np.ndarray:
    """gap2's satellite look (uint8 RGB -> uint8 RGB): seasonal desaturation, strong channel
    cross-talk, a cool-green cast, heavy haze, an optics blur (over ``valid`` pixels only, so
    that empty areas do not bleed in), colour noise per channel, then JPEG."""
    from geotiles.image_effects import masked_blur, scale_saturation, white_balance

    x = scale_saturation(rgb.astype(np.float32) / 255.0, HARSH_SATURATION)
    x = white_balance(np.clip(x, 0, 1) @ HARSH_MIX.T, HARSH_GAINS)
    x = np.clip(x, 0, 1) * np.float32(1 - HARSH_HAZE) + HARSH_AIRLIGHT * np.float32(HARSH_HAZE)
    x = masked_blur(x, HARSH_BLUR_PX, valid) * 255.0
    x = x + rng.normal(0, HARSH_NOISE, x.shape).astype(np.float32)
    return decode_jpeg(encode_jpeg(np.clip(x, 0, 255).astype(np.uint8), jpeg_quality))


# gap3's look, fixed on 2026-12-20 before any run of it (see results/robust_notes.md): a mosaic of
# acquisitions, each strip with its own colour, then a flat, over-sharpened product.
MOSAIC_STRIP_M, MOSAIC_GAIN = 400.0, (0.85, 1.15)
MOSAIC_GAMMA, MOSAIC_GAINS = 1.6, (1.15, 0.90, 0.95)
MOSAIC_MIX = np.array([[0.75, 0.10, 0.15], [0.10, 0.78, 0.12], [0.12, 0.10, 0.78]], np.float32)
MOSAIC_CONTRAST, MOSAIC_BLUR_PX = 0.7, 0.8
MOSAIC_NOISE_LUMA, MOSAIC_NOISE_COLOUR = 4.0, 3.0


def mosaic_look(rgb: np.ndarray, rng: np.random.Generator, jpeg_quality: int,
                valid: np.ndarray | None = None, gsd_m: float = 1.2) -> np.ndarray:
    """gap3's satellite look (uint8 RGB -> uint8 RGB): vertical strips MOSAIC_STRIP_M wide, each
    with its own per-channel gains (uniform in MOSAIC_GAIN), as a mosaic of acquisitions; a
    gamma of 1.6; a warm-magenta cast; channel cross-talk (another pattern than the other
    looks'); contrast 0.7 about the mean; an optics blur, then an over-sharpening unsharp mask;
    noise on luminance and per channel; then JPEG."""
    from PIL import Image, ImageFilter

    from geotiles.image_effects import masked_blur, scale_contrast, tone_curve, white_balance

    x = rgb.astype(np.float32) / 255.0
    width = max(1, int(round(MOSAIC_STRIP_M / gsd_m)))
    for start in range(0, x.shape[1], width):
        x[:, start:start + width] *= rng.uniform(*MOSAIC_GAIN, size=3).astype(np.float32)
    x = white_balance(tone_curve(x, MOSAIC_GAMMA), MOSAIC_GAINS)
    x = scale_contrast(np.clip(x, 0, 1) @ MOSAIC_MIX.T, MOSAIC_CONTRAST)
    x = masked_blur(np.clip(x, 0, 1), MOSAIC_BLUR_PX, valid)
    sharpened = Image.fromarray((np.clip(x, 0, 1) * 255).astype(np.uint8)).filter(
        ImageFilter.UnsharpMask(radius=2, percent=120, threshold=1))
    x = np.asarray(sharpened, np.float32)
    x = x + rng.normal(0, MOSAIC_NOISE_LUMA, x.shape[:2]).astype(np.float32)[..., None]
    x = x + rng.normal(0, MOSAIC_NOISE_COLOUR, x.shape).astype(np.float32)
    return decode_jpeg(encode_jpeg(np.clip(x, 0, 255).astype(np.uint8), jpeg_quality))


# gap4's look, fixed on 2026-12-21 before any run of it (see results/robust_notes.md): the
# pan-sharpened product of another sensor, its colour four times coarser than its luminance.
PANSHARP_GRADIENT, PANSHARP_GRADIENT_BEARING_DEG = (0.85, 1.15), 30.0
PANSHARP_HUE_DEG, PANSHARP_SATURATION, PANSHARP_GAMMA = 20.0, 1.4, 0.8
PANSHARP_CHROMA_FACTOR, PANSHARP_NOISE_LUMA = 4, 2.0


def pansharp_look(rgb: np.ndarray, rng: np.random.Generator, jpeg_quality: int,
                  valid: np.ndarray | None = None) -> np.ndarray:
    """gap4's satellite look (uint8 RGB -> uint8 RGB): an illumination gradient across the
    scene (gain 0.85 to 1.15 towards a bearing of 30 degrees); another sensor's bands, as a hue
    turned by 20 degrees about the grey axis; a vivid product (saturation 1.4) with lifted
    mid-tones (gamma 0.8); pan-sharpening, its colour (the difference from luma) area-averaged
    over 4 x 4 pixels and spread back bilinearly while the luminance stays sharp; noise on
    luminance; then JPEG."""
    from PIL import Image

    from geotiles.image_effects import LUMA_RGB, scale_saturation, tone_curve

    x = rgb.astype(np.float32) / 255.0
    rows, cols = x.shape[:2]
    bearing = np.deg2rad(PANSHARP_GRADIENT_BEARING_DEG)
    along = (np.arange(cols, dtype=np.float32)[None, :] * np.sin(bearing)
             - np.arange(rows, dtype=np.float32)[:, None] * np.cos(bearing))
    along = (along - along.min()) / max(float(along.max() - along.min()), 1e-6)
    low, high = PANSHARP_GRADIENT
    x = x * (low + (high - low) * along)[..., None]
    x = np.clip(x, 0, 1) @ hue_rotation(PANSHARP_HUE_DEG).T
    x = tone_curve(scale_saturation(np.clip(x, 0, 1), PANSHARP_SATURATION), PANSHARP_GAMMA)
    luma = x @ LUMA_RGB
    small = (max(1, cols // PANSHARP_CHROMA_FACTOR), max(1, rows // PANSHARP_CHROMA_FACTOR))
    chroma = np.stack([
        np.asarray(Image.fromarray(np.ascontiguousarray(x[..., band] - luma, np.float32))
                   .resize(small, Image.Resampling.BOX)
                   .resize((cols, rows), Image.Resampling.BILINEAR), np.float32)
        for band in range(3)], axis=-1)
    x = (luma[..., None] + chroma) * 255.0
    x = x + rng.normal(0, PANSHARP_NOISE_LUMA, x.shape[:2]).astype(np.float32)[..., None]
    return decode_jpeg(encode_jpeg(np.clip(x, 0, 255).astype(np.uint8), jpeg_quality))


# gap5's look, fixed on 2026-12-21 before any run of it (see results/robust_notes.md): a product
# of another season under scattered cloud, its vegetation dry and its sun low.
SEASON_STRAW, SEASON_GREEN_SPAN, SEASON_DRY_SHARE = (0.62, 0.55, 0.38), 0.06, 0.8
SEASON_GAMMA, SEASON_CONTRAST, SEASON_CLOUD_CELL_M = 1.2, 1.15, 90.0
SEASON_SHADOW, SEASON_THIN_CLOUD = 0.4, 0.35
SEASON_CLOUD_RGB = np.array([0.92, 0.93, 0.95], np.float32)
SEASON_BLUR_PX, SEASON_NOISE = 0.7, 3.0


def relief(rng: np.random.Generator, rows: int, cols: int, cell_px: float) -> np.ndarray:
    """Smooth random relief (rows, cols): unit noise on a grid of ``cell_px`` cells, spread
    bicubically over the image (the looks' clouds and haze)."""
    from PIL import Image

    grid = rng.normal(size=(int(rows / cell_px) + 2, int(cols / cell_px) + 2)).astype(np.float32)
    return np.asarray(Image.fromarray(grid).resize((cols, rows), Image.Resampling.BICUBIC), np.float32)


def cloud_field(rng: np.random.Generator, rows: int, cols: int, cell_px: float) -> np.ndarray:
    """A smooth random cover in [0, 1] (rows, cols): :func:`relief` where it stands above 0.8
    (about a fifth of the ground, in blobs a few cells wide), ramping to full over another 0.6."""
    return np.clip((relief(rng, rows, cols, cell_px) - 0.8) / 0.6, 0.0, 1.0)


def seasonal_look(rgb: np.ndarray, rng: np.random.Generator, jpeg_quality: int,
                  valid: np.ndarray | None = None, gsd_m: float = 0.9) -> np.ndarray:
    """gap5's satellite look (uint8 RGB -> uint8 RGB): another season, its vegetation dry (each
    pixel in proportion to its green excess, up to 80 %, towards the straw colour of its own
    luma, 0.62 : 0.55 : 0.38; the rest untouched); a low sun (gamma 1.2, contrast 1.15); scattered
    cloud (shadows darkening by up to 40 %, and thin cloud veiling other places by up to 35 %
    towards white, each a smooth random field with cells of 90 m); an optics blur of 0.7 px;
    colour noise of 3/255; then JPEG."""
    from geotiles.image_effects import LUMA_RGB, masked_blur, scale_contrast, tone_curve

    x = rgb.astype(np.float32) / 255.0
    rows, cols = x.shape[:2]
    green = x[..., 1] - 0.5 * (x[..., 0] + x[..., 2])
    dry = SEASON_DRY_SHARE * np.clip(green / SEASON_GREEN_SPAN, 0.0, 1.0)[..., None]
    straw = np.asarray(SEASON_STRAW, np.float32)
    x = x * (1 - dry) + (x @ LUMA_RGB)[..., None] * (straw / (straw @ LUMA_RGB)) * dry
    x = scale_contrast(tone_curve(np.clip(x, 0, 1), SEASON_GAMMA), SEASON_CONTRAST)
    cell = SEASON_CLOUD_CELL_M / gsd_m
    shadow = cloud_field(rng, rows, cols, cell)[..., None]
    veil = cloud_field(rng, rows, cols, cell)[..., None]
    x = np.clip(x, 0, 1) * (1 - SEASON_SHADOW * shadow)
    x = x * (1 - SEASON_THIN_CLOUD * veil) + SEASON_CLOUD_RGB * (SEASON_THIN_CLOUD * veil)
    x = masked_blur(x, SEASON_BLUR_PX, valid) * 255.0
    x = x + rng.normal(0, SEASON_NOISE, x.shape).astype(np.float32)
    return decode_jpeg(encode_jpeg(np.clip(x, 0, 255).astype(np.uint8), jpeg_quality))


# gap6's look, fixed on 2026-12-21 before any run of it (see results/robust_notes.md): a product
# of the wet season from a pushbroom sensor, under valley haze that thickens and thins.
WET_DEEPEN, WET_GREEN_SPAN, WET_DARKEN, WET_SATURATION = 0.6, 0.06, 0.75, 1.4
WET_HAZE, WET_HAZE_CELL_M = (0.08, 0.40), 250.0
WET_AIRLIGHT = np.array([0.70, 0.76, 0.86], np.float32)
WET_GAINS, WET_GAMMA = (0.93, 1.00, 1.10), 0.9
WET_BLUR_PX, WET_NOISE_LUMA = (1.3, 0.4), 3.0  # (across rows, i.e. along x; along columns)


def wet_look(rgb: np.ndarray, rng: np.random.Generator, jpeg_quality: int,
             valid: np.ndarray | None = None, gsd_m: float = 1.1) -> np.ndarray:
    """gap6's satellite look (uint8 RGB -> uint8 RGB): the wet season, its vegetation lush (each
    pixel in proportion to its green excess over 0.06, up to 60 %, towards itself darkened to
    0.75 and saturated 1.4); valley haze towards a blue-grey airlight (0.70, 0.76, 0.86), from
    0.08 to 0.40 across the scene as a smooth random field of 250 m cells; another sensor's
    balance (gains 0.93, 1.00, 1.10) and gamma 0.9; a pushbroom's smear (blur sigma 1.3 px
    along x, 0.4 px along y); noise of 3/255 on luminance; then JPEG."""
    from scipy import ndimage

    from geotiles.image_effects import scale_saturation, tone_curve, white_balance

    x = rgb.astype(np.float32) / 255.0
    rows, cols = x.shape[:2]
    green = x[..., 1] - 0.5 * (x[..., 0] + x[..., 2])
    lush = WET_DEEPEN * np.clip(green / WET_GREEN_SPAN, 0.0, 1.0)[..., None]
    deep = np.clip(scale_saturation(x * np.float32(WET_DARKEN), WET_SATURATION), 0, 1)
    x = x * (1 - lush) + deep * lush
    field = relief(rng, rows, cols, WET_HAZE_CELL_M / gsd_m)
    low, high = WET_HAZE
    spread = max(float(field.max() - field.min()), 1e-6)
    haze = (low + (high - low) * (field - field.min()) / spread)[..., None]
    x = x * (1 - haze) + WET_AIRLIGHT * haze
    x = tone_curve(white_balance(np.clip(x, 0, 1), WET_GAINS), WET_GAMMA)
    weights = np.ones((rows, cols), np.float32) if valid is None else valid.astype(np.float32)
    sigma = (WET_BLUR_PX[1], WET_BLUR_PX[0], 0)
    blurred = ndimage.gaussian_filter(x * weights[..., None], sigma)
    norm = ndimage.gaussian_filter(weights, sigma[:2])[..., None]
    x = np.where(norm > 1e-6, blurred / np.maximum(norm, 1e-6), x) * 255.0
    x = x + rng.normal(0, WET_NOISE_LUMA, x.shape[:2]).astype(np.float32)[..., None]
    return decode_jpeg(encode_jpeg(np.clip(x, 0, 255).astype(np.uint8), jpeg_quality))


# gap7's look, fixed on 2026-12-22 before any run of it (see results/robust_notes.md): an archive
# aerial mosaic of film frames, each vignetted and exposed on its own, scanned with film grain.
ARCHIVE_FRAME_M, ARCHIVE_VIGNETTE = 300.0, 0.25
ARCHIVE_EXPOSURE, ARCHIVE_TILT = (0.9, 1.1), 0.05
ARCHIVE_SATURATION, ARCHIVE_SEPIA, ARCHIVE_SEPIA_RGB = 0.7, 0.15, (1.07, 1.0, 0.85)
ARCHIVE_CONTRAST, ARCHIVE_GRAIN, ARCHIVE_GRAIN_PX, ARCHIVE_BLUR_PX = 1.25, 5.0, 1.0, 0.6


def archive_look(rgb: np.ndarray, rng: np.random.Generator, jpeg_quality: int,
                 valid: np.ndarray | None = None, gsd_m: float = 0.8) -> np.ndarray:
    """gap7's satellite look (uint8 RGB -> uint8 RGB): an archive mosaic of square film frames
    300 m wide (the grid at a random offset), each vignetted (gain falling from 1 at its centre
    to 0.75 at its corners, with the squared distance) and with its own exposure (a gain uniform
    in 0.9..1.1) and colour temperature (red and blue gains 1 + t and 1 - t, t uniform within
    0.05); then faded film (saturation 0.7, a sepia tint of 15 % towards luma coloured 1.07 :
    1.00 : 0.85), a hard print (contrast 1.25), an optics blur of 0.6 px, film grain (luminance
    noise clumped by a 1 px blur, 5/255 after it), and JPEG."""
    from scipy import ndimage

    from geotiles.image_effects import LUMA_RGB, masked_blur, scale_contrast, scale_saturation

    x = rgb.astype(np.float32) / 255.0
    rows, cols = x.shape[:2]
    frame = ARCHIVE_FRAME_M / gsd_m
    offset = rng.uniform(0, frame, size=2)
    gain = np.ones((rows, cols, 3), np.float32)
    row_frame = np.floor((np.arange(rows) + offset[0]) / frame).astype(int)
    col_frame = np.floor((np.arange(cols) + offset[1]) / frame).astype(int)
    u = 2 * ((np.arange(rows) + offset[0]) / frame - row_frame) - 1  # -1..1 across a frame
    v = 2 * ((np.arange(cols) + offset[1]) / frame - col_frame) - 1
    vignette = 1 - ARCHIVE_VIGNETTE * (u[:, None] ** 2 + v[None, :] ** 2) / 2
    gain *= vignette[..., None].astype(np.float32)
    for r in np.unique(row_frame):
        for c in np.unique(col_frame):
            exposure, tilt = rng.uniform(*ARCHIVE_EXPOSURE), rng.uniform(-ARCHIVE_TILT, ARCHIVE_TILT)
            cell = np.ix_(row_frame == r, col_frame == c)
            gain[cell] *= np.float32(exposure) * np.array([1 + tilt, 1.0, 1 - tilt], np.float32)
    x = np.clip(x * gain, 0, 1)
    x = scale_saturation(x, ARCHIVE_SATURATION)
    x = x * (1 - ARCHIVE_SEPIA) + (x @ LUMA_RGB)[..., None] * np.asarray(
        ARCHIVE_SEPIA_RGB, np.float32) * ARCHIVE_SEPIA
    x = scale_contrast(np.clip(x, 0, 1), ARCHIVE_CONTRAST)
    x = masked_blur(x, ARCHIVE_BLUR_PX, valid) * 255.0
    grain = ndimage.gaussian_filter(rng.normal(size=(rows, cols)).astype(np.float32), ARCHIVE_GRAIN_PX)
    grain *= np.float32(ARCHIVE_GRAIN / max(float(grain.std()), 1e-6))
    x = x + grain[..., None]
    return decode_jpeg(encode_jpeg(np.clip(x, 0, 255).astype(np.uint8), jpeg_quality))


# gap8's look, fixed on 2026-12-22 before any run of it (see results/robust_notes.md): a dusty
# pre-monsoon product, orthorectified on a coarse terrain model, over-exposed and posterised.
ORTHO_WARP_M, ORTHO_WARP_CELL_M = 1.5, 200.0
DUST_GAINS, DUST_HAZE, DUST_AIRLIGHT = (1.12, 1.08, 0.80), 0.20, (0.80, 0.72, 0.60)
ORTHO_EXPOSURE, ORTHO_BLACK, ORTHO_LEVELS = 1.3, 0.06, 32


def ortho_look(rgb: np.ndarray, rng: np.random.Generator, jpeg_quality: int,
               valid: np.ndarray | None = None, gsd_m: float = 0.9) -> np.ndarray:
    """gap8's satellite look (uint8 RGB -> uint8 RGB): orthorectified on a coarse terrain
    model, so the ground is displaced by a smooth random field (each axis its own
    :func:`relief` of 200 m cells, scaled to a standard deviation of 1.5 m, sampled
    bilinearly); pre-monsoon dust (gains 1.12 : 1.08 : 0.80, then haze 0.20 towards a dust
    airlight 0.80 : 0.72 : 0.60); over-exposed (gain 1.3, clipped: bright roofs burn out);
    lifted blacks (0.06); posterised to 32 levels per channel; then JPEG."""
    from scipy import ndimage

    from geotiles.image_effects import white_balance

    x = rgb.astype(np.float32) / 255.0
    rows, cols = x.shape[:2]
    cell = ORTHO_WARP_CELL_M / gsd_m
    shifts = []
    for _ in range(2):
        field = relief(rng, rows, cols, cell)
        shifts.append(field * np.float32(ORTHO_WARP_M / gsd_m / max(float(field.std()), 1e-6)))
    grid_r, grid_c = np.meshgrid(np.arange(rows, dtype=np.float32),
                                 np.arange(cols, dtype=np.float32), indexing="ij")
    where = [grid_r + shifts[0], grid_c + shifts[1]]
    x = np.stack([ndimage.map_coordinates(x[..., band], where, order=1, mode="nearest")
                  for band in range(3)], axis=-1)
    x = white_balance(x, DUST_GAINS)
    airlight = np.asarray(DUST_AIRLIGHT, np.float32)
    x = np.clip(x, 0, 1) * np.float32(1 - DUST_HAZE) + airlight * np.float32(DUST_HAZE)
    x = np.clip(x * np.float32(ORTHO_EXPOSURE), 0, 1)
    x = ORTHO_BLACK + (1 - ORTHO_BLACK) * x
    x = np.rint(np.round(x * (ORTHO_LEVELS - 1)) / (ORTHO_LEVELS - 1) * 255.0)
    return decode_jpeg(encode_jpeg(np.clip(x, 0, 255).astype(np.uint8), jpeg_quality))


@dataclass(frozen=True)
class Look:
    """How a look's satellite raster is made: a neutral ``geotiles degrade`` of the orthophoto
    to ``gsd_m`` in UTM, shifted by ``shift_m`` (east, north) metres, then ``look`` on the whole
    image with ``jpeg`` quality and a generator seeded with ``seed``."""

    gsd_m: float
    shift_m: tuple[float, float]
    jpeg: int
    seed: int
    look: Callable  # (rgb, rng, jpeg_quality, valid) -> rgb

    def make(self, ortho: str | os.PathLike, target: Path, nodata: float | None) -> Path:
        """The raster at ``target``, made once (the neutral version of ``ortho``, whose empty
        areas are ``nodata``, is kept beside it as ``plain_NAME``); empty areas stay 0, valid
        pixels are at least 1."""
        import rasterio

        from geotiles.degrade import DegradeSettings, degrade
        from geotiles.outputs import atomic_file

        if target.is_file():
            return target
        plain = target.with_name(f"plain_{target.name}")
        if not plain.is_file():
            neutral = DegradeSettings(gsd_m=self.gsd_m, blur_sigma_px=0.0, saturation=1.0,
                                      white_balance=(1.0, 1.0, 1.0), gamma=1.0, black_level=0.0,
                                      white_level=1.0, noise_sigma=0.0, jpeg_quality=None,
                                      shift_m=self.shift_m)
            degrade(ortho, plain, neutral, nodata=nodata)
        with rasterio.open(plain) as source:
            profile, pixels = source.profile, np.moveaxis(source.read(), 0, -1)
        valid = (pixels != 0).any(axis=2)
        out = self.look(pixels, np.random.default_rng(self.seed), self.jpeg, valid)
        out = np.maximum(out, 1)
        out[~valid] = 0
        with atomic_file(target) as temporary, rasterio.open(temporary, "w", **profile) as dst:
            dst.write(np.moveaxis(out, -1, 0))
        return target
