"""What one run trains with (its data, model and optimiser) and where it stands."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..model.encoder import Encoder
from .config import (
    TrainConfig,
)
from .ground import GroundViews
from .pairs import PairTables
from .processes import Ranks

LAST, BEST, METRICS_FILE = "last.pt", "best.pt", "metrics.csv"


class NonFiniteLoss(RuntimeError):
    """Training stopped because a loss was NaN or infinite; the last good checkpoint is kept."""


@dataclass
class TrainResult:
    out: Path
    encoder: Encoder  # as trained, on the training device
    history: list[dict]  # rank 0: one row per epoch, as in metrics.csv; other ranks: empty
    best_epoch: int | None


@dataclass
class Trainer:
    """What one run trains with: its data, model and optimiser, and where it writes."""

    config: TrainConfig
    out: Path
    ranks: Ranks
    tables: PairTables
    cache: np.ndarray  # decoded images, (N, S, S, 3) uint8
    neighbour_index: np.ndarray
    loss_neighbours: tuple | None  # (index, distance) tensors when a geographic part is on
    encoder: Encoder
    model: torch.nn.Module  # the encoder, or its DDP wrapper
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LambdaLR
    scaler: torch.amp.GradScaler | None
    amp_dtype: torch.dtype | None
    locations_per_batch: int
    local_pairs: slice  # this rank's share of a global batch
    validating: bool  # the run validates (the index has 'val' queries and val_every > 0)
    columns: list[str]
    ground: GroundViews | None = None  # heading_doubt_ground's views (g2cl.train.ground)


@dataclass
class Progress:
    """Where the run stands: the epochs done, the best score so far, the metrics rows."""

    epoch: int = 0
    best_score: list | None = None
    best_epoch: int | None = None
    history: list[dict] = field(default_factory=list)
