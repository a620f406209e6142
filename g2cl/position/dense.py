"""Dense registration of a view in a map window, for imagery that local features cannot match:
another year, another season, coarse pixels.

Between two NAIP years of the same farmland SIFT finds two or three mutual matches per view
(the crops have changed colour and texture); the field edges, roads, shelterbelts and
shorelines are still where they were. What survives is the *direction* of the intensity
edges, not their sign or strength. So both images become channel features of oriented
gradients (the CFOG descriptor of Ye et al., 2019, for multimodal remote-sensing registration):
per pixel, the absolute gradient along ``bins`` directions over 180 degrees, smoothed by a
Gaussian of ``sigma`` px and scaled to unit length across the channels. The view, turned to
the window's north by its heading and scaled to the window's pixels by its altitude, is then
slid over the window: the masked normalised cross-correlation of the two feature images at
every offset (OpenCV's ``matchTemplate``), the best offset refined to a fraction of a pixel
by a parabola through its neighbours.

What is searched: translation only, at each rotation the heading prior allows (the compass,
or its 180-degree flip where the prior doubts it) and at the altitude prior's scale. A fit is
plausible when its correlation peak is high (``RegisterConfig.min_score``), clearly above the
best peak elsewhere in the window (``min_peak_ratio``; a periodic field pattern gives twin
peaks) and the view lies mostly over mapped ground (``min_spread`` of its pixels on valid map
data). In the :class:`~g2cl.position.register.TileMatch` it returns, ``matches`` counts the
view's pixels compared, ``inliers`` that count weighted by the correlation and ``spread`` the
share over valid data.
"""

from __future__ import annotations

import math
import weakref

import cv2
import numpy as np

from .map_windows import MapWindow
from .register import TileMatch
from .settings import RegisterConfig

BINS = 8
SIGMA_PX = 1.0
# Offsets this close to the best one belong to its peak; the best beyond them is the runner-up.
PEAK_RADIUS_PX = 6
_WINDOW_FEATURES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def oriented_gradients(image: np.ndarray, bins: int = BINS, sigma: float = SIGMA_PX) -> np.ndarray:
    """(H, W, bins) float32 channel features of oriented gradients of an RGB or grey image."""
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    grey = grey.astype(np.float32)
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3)
    angles = (np.pi * np.arange(bins) / bins).astype(np.float32)
    channels = np.abs(gx[..., None] * np.cos(angles) + gy[..., None] * np.sin(angles))
    if sigma > 0:
        channels = cv2.GaussianBlur(channels, (0, 0), sigma).reshape(channels.shape)
    return (channels / (np.linalg.norm(channels, axis=-1, keepdims=True) + 1e-3)).astype(np.float32)


def window_features(window: MapWindow) -> np.ndarray:
    """The window's oriented gradients, computed once per window."""
    if window not in _WINDOW_FEATURES:
        _WINDOW_FEATURES[window] = oriented_gradients(window.pixels)
    return _WINDOW_FEATURES[window]


def masked_ncc(features: np.ndarray, template: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Normalised cross-correlation of ``template`` (h x w x C, counted where ``mask``) at
    every offset inside ``features`` (H x W x C), summed over the channels: (H-h+1, W-w+1)."""
    weight = mask.astype(np.float32)
    count = float(weight.sum())
    numerator = 0.0
    window_var = 0.0
    template_var = 0.0
    for channel in range(template.shape[2]):
        values = template[..., channel] * weight
        centred = (values - values.sum() / count) * weight
        image = np.ascontiguousarray(features[..., channel])
        numerator = numerator + cv2.matchTemplate(image, centred, cv2.TM_CCORR)
        sums = cv2.matchTemplate(image, weight, cv2.TM_CCORR)
        squares = cv2.matchTemplate(image * image, weight, cv2.TM_CCORR)
        window_var = window_var + squares - sums * sums / count
        template_var += float((centred * centred).sum())
    return numerator / np.sqrt(np.maximum(window_var, 1e-6) * max(template_var, 1e-12))


def turned_view(view: np.ndarray, clockwise_deg: float, scale: float) -> tuple[np.ndarray,
                                                                                np.ndarray,
                                                                                np.ndarray]:
    """The view turned clockwise on screen and scaled, on a canvas that holds all of it:
    (pixels, mask of the view's own pixels, 2x3 matrix view pixel -> canvas pixel)."""
    height, width = view.shape[:2]
    matrix = cv2.getRotationMatrix2D((width / 2, height / 2), -clockwise_deg, scale)
    cos, sin = abs(matrix[0, 0]), abs(matrix[0, 1])
    size = (math.ceil(height * sin + width * cos), math.ceil(height * cos + width * sin))
    matrix[0, 2] += size[0] / 2 - width / 2
    matrix[1, 2] += size[1] / 2 - height / 2
    pixels = cv2.warpAffine(view, matrix, size, flags=cv2.INTER_AREA if scale < 1 else
                            cv2.INTER_LINEAR)
    inside = cv2.warpAffine(np.full((height, width), 255, np.uint8), matrix, size,
                            flags=cv2.INTER_NEAREST)
    # The rim's gradients are the canvas edge's, not the ground's.
    inside = cv2.erode(inside, np.ones((5, 5), np.uint8)) > 0
    return pixels, inside, matrix


def dense_fit(view: np.ndarray, window: MapWindow, *, heading_deg: float,
              corrections_deg: tuple[float, ...], scale: float,
              config: RegisterConfig) -> TileMatch:
    """The best translation of the unturned ``view`` in ``window``, at heading ``heading_deg``
    plus each of ``corrections_deg`` and ``scale`` window pixels per view pixel; the
    returned match's ``rotation_deg`` is the correction that won."""
    best = None
    features = window_features(window)
    for correction in corrections_deg:
        pixels, inside, matrix = turned_view(view, heading_deg + correction + window.north_deg,
                                             scale)
        if pixels.shape[0] >= features.shape[0] or pixels.shape[1] >= features.shape[1] or \
                inside.sum() < 64:
            continue
        scores = masked_ncc(features, oriented_gradients(pixels), inside)
        row, column = np.unravel_index(int(np.argmax(scores)), scores.shape)
        if best is None or scores[row, column] > best[0][best[1], best[2]]:
            best = (scores, row, column, correction, matrix, inside)
    if best is None:
        return TileMatch(0, 0, scale, math.nan, 0.0, None, "the view is larger than the map window")
    return _judged(*best, window, scale, config)


def _judged(scores, row, column, correction, matrix, inside, window, scale,
            config) -> TileMatch:
    peak = float(scores[row, column])
    others = scores.copy()
    others[max(0, row - PEAK_RADIUS_PX): row + PEAK_RADIUS_PX + 1,
           max(0, column - PEAK_RADIUS_PX): column + PEAK_RADIUS_PX + 1] = -np.inf
    runner_up = float(others.max()) if np.isfinite(others).any() else 0.0
    ratio = peak / runner_up if runner_up > 0 else math.inf
    dy, dx = _subpixel(scores, row, column)
    placed = matrix.copy()
    placed[:, 2] += (column + dx, row + dy)
    count = int(inside.sum())
    height, width = inside.shape
    valid = window.valid[row: row + height, column: column + width]
    spread = float((valid & inside).sum()) / count
    failure = ""
    if peak < config.min_score:
        failure = f"correlation {peak:.3f}, below {config.min_score}"
    elif ratio < config.min_peak_ratio:
        failure = f"correlation peak {ratio:.2f} times the next, below {config.min_peak_ratio}"
    elif spread < config.min_map_share:
        failure = f"{spread:.0%} of the view lies on mapped ground"
    return TileMatch(count, round(peak * count), scale, float(correction), spread, placed, failure)


def _subpixel(scores: np.ndarray, row: int, column: int) -> tuple[float, float]:
    """The peak's offset from (row, column), by a parabola through it and each axis's
    neighbours (0 at the border)."""
    def vertex(before, at, after):
        curve = before - 2 * at + after
        return 0.0 if curve >= 0 else float(np.clip(0.5 * (before - after) / curve, -0.5, 0.5))

    height, width = scores.shape
    dy = vertex(*scores[row - 1: row + 2, column]) if 0 < row < height - 1 else 0.0
    dx = vertex(*scores[row, column - 1: column + 2]) if 0 < column < width - 1 else 0.0
    return dy, dx
