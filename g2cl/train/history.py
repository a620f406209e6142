"""A run's metrics.csv: one row per epoch, rewritten whole at each epoch."""

from __future__ import annotations

import csv
from pathlib import Path

from geotiles.outputs import atomic_file

from .config import (
    TrainConfig,
)
from .parts import GEOGRAPHIC_PARTS


def metric_columns(config: TrainConfig, has_validation: bool) -> list[str]:
    columns = ["epoch", "lr", "loss_total", *(f"loss_{part}" for part in config.parts)]
    columns += [f"{part}_neighbour_share" for part in GEOGRAPHIC_PARTS if part in config.parts]
    if has_validation:
        columns += ["val_recall_1", "val_recall_5", "val_sdm_1"]
    return columns + ["pairs_per_s", "seconds"]


def write_metrics(path: Path, columns: list[str], rows: list[dict]) -> None:
    """The whole CSV rewritten atomically: a resumed run drops rows past its checkpoint."""
    with atomic_file(path) as temporary, open(temporary, "w", newline="") as stream:
        writer = csv.DictWriter(stream, fieldnames=columns, restval="")
        writer.writeheader()
        writer.writerows(rows)


def read_metrics(path: Path, up_to_epoch: int) -> list[dict]:
    if not path.is_file():
        return []
    with open(path, newline="") as stream:
        return [row for row in csv.DictReader(stream) if int(row["epoch"]) <= up_to_epoch]
