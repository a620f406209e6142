"""The heading-doubt turn made from the ground around each view, not from reflected borders.

``heading_doubt_deg`` turns every UAV view by up to that much: the error of the nearest of
``--heading unknown``'s bearings. A north-up view cut to side / sqrt 2 and turned again has
corners that are not in it; reflecting its borders fills them with ground that does not exist,
which a query never shows (a query at any bearing is cut from its own frame). With
``heading_doubt_ground`` the views are cached once more, as
:func:`g2cl.model.images.ground_square` (north-up, the whole short side, whose inscribed disc is
ground), at sqrt 2 times the image size; a batch's views are turned there and cut to the same
ground as the north-up square, so every pixel is real."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from .cache import build_image_cache
from .pairs import PairTables


@dataclass(frozen=True)
class GroundViews:
    """The ground squares of a run's training views with a heading, and where each image of the
    run has its square (-1: none, e.g. a satellite tile)."""

    pixels: np.ndarray  # (M, W, W, 3) uint8, W = ceil(sqrt 2 x image size)
    row_of: np.ndarray  # (N,) int64 over the run's images

    def turned(self, image_ids: np.ndarray, pixels: np.ndarray, draws: Tensor,
               degrees: float) -> tuple[np.ndarray, Tensor]:
        """``pixels`` (n, S, S, 3) of ``image_ids`` with each view that has a ground square
        replaced by that square turned by (2 draw - 1) x ``degrees`` and cut to S; the draws
        with those views' set to 0.5 (no turn left for :func:`g2cl.train.augment.augment`)."""
        rows = self.row_of[image_ids]
        has = rows >= 0
        if not has.any():
            return pixels, draws
        out = np.array(pixels, copy=True)
        out[has] = turn_and_cut(np.asarray(self.pixels[rows[has]]), draws[torch.from_numpy(has)],
                                degrees, pixels.shape[1])
        return out, torch.where(torch.from_numpy(has), torch.full_like(draws, 0.5), draws)


def turn_and_cut(squares: np.ndarray, draws: Tensor, degrees: float, size: int) -> np.ndarray:
    """uint8 (n, W, W, 3) ground squares -> uint8 (n, size, size, 3): each turned about its
    centre by (2 draw - 1) x ``degrees`` (bilinear; the same sense as augment's turn) and cut to
    the central W / sqrt 2 square, which lies inside the disc at every angle."""
    x = torch.from_numpy(np.ascontiguousarray(squares)).permute(0, 3, 1, 2).float()
    angle = torch.deg2rad(degrees * (2.0 * draws.float() - 1.0))
    cos, sin = torch.cos(angle) / math.sqrt(2.0), torch.sin(angle) / math.sqrt(2.0)
    zero = torch.zeros_like(cos)
    theta = torch.stack([torch.stack([cos, -sin, zero], dim=1),
                         torch.stack([sin, cos, zero], dim=1)], dim=1)
    grid = F.affine_grid(theta, [len(x), 3, size, size], align_corners=False)
    out = F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy()


def ground_views(tables: PairTables, image_size: int, cache_dir: str | os.PathLike, *, workers: int = 2,
                 progress: bool = False) -> GroundViews | None:
    """The ground squares of ``tables``' training views that have a heading (None when none
    has), decoded once into their own cache next to the run's."""
    train_views = np.concatenate([tables.uav_of[row] for row in tables.train_rows]
                                 + [np.empty(0, np.int64)]).astype(np.int64)
    rows = np.unique(train_views[np.isfinite(tables.headings[train_views])])
    if len(rows) == 0:
        return None
    pixels = build_image_cache([tables.images[row] for row in rows],
                               math.ceil(math.sqrt(2.0) * image_size), cache_dir,
                               headings=tables.headings[rows], workers=workers, progress=progress,
                               ground=True)
    row_of = np.full(len(tables.images), -1, np.int64)
    row_of[rows] = np.arange(len(rows))
    return GroundViews(pixels, row_of)
