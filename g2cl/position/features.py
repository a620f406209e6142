"""Local features for registration: SIFT keypoints, mutual ratio-test matches, the inliers' spread."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import cv2
import numpy as np

if TYPE_CHECKING:  # for annotations; the functions that use pandas import it themselves
    pass


@dataclass(frozen=True)
class Features:
    points: np.ndarray  # (N, 2) float32, continuous pixel coordinates
    descriptors: np.ndarray  # (N, D) float32
    # What a learned matcher needs besides (LightGlue: the extractor's own tensors).
    extra: dict | None = field(default=None, compare=False, repr=False)


def sift_features(image: np.ndarray, max_features: int) -> Features:
    """SIFT keypoints and descriptors of an RGB or grey uint8 image."""
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    keypoints, descriptors = cv2.SIFT_create(nfeatures=max_features).detectAndCompute(grey, None)
    if descriptors is None:
        return Features(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32))
    points = np.array([k.pt for k in keypoints], np.float32).reshape(-1, 2) + 0.5
    return Features(points, descriptors)


def mutual_ratio_matches(a: np.ndarray, b: np.ndarray, ratio: float) -> np.ndarray:
    """(M, 2) index pairs (row of a, row of b) that pass the ratio test and are mutual nearest
    neighbours in L2."""
    if len(a) < 2 or len(b) < 2:
        return np.zeros((0, 2), np.intp)
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    best_in_a = np.array([m.trainIdx for m in matcher.match(b, a)])
    pairs = [(m.queryIdx, m.trainIdx) for m, n in matcher.knnMatch(a, b, k=2)
             if m.distance < ratio * n.distance and best_in_a[m.trainIdx] == m.queryIdx]
    return np.array(pairs, np.intp).reshape(-1, 2)


def hull_share(points: np.ndarray, width: float, height: float) -> float:
    """Area of the points' convex hull as a share of the width x height frame."""
    if len(points) < 3:
        return 0.0
    hull = cv2.convexHull(points.astype(np.float32))
    return float(cv2.contourArea(hull)) / (width * height)
